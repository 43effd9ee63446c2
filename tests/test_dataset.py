"""Dataset storage, splits, the fast augmenting loader, and `mreg make-dataset` (resume, skips)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from mreg import cli
from mreg.data import dataset as ds
from mreg.data.make import capture_to_record


def _fake_data(n=6, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(400, 600, (n, 160, 160))
    u = np.arange(160)[None, None, :] - 80.0
    v = np.arange(160)[None, :, None] - 80.0
    xyz = np.stack([u * z / 470, v * z / 470, z], -1)
    valid = rng.random((n, 160, 160)) > 0.1
    label = ((u**2 + v**2) < 900).astype(np.uint8) * valid
    return {"xyz": ds.encode_xyz(xyz, valid), "valid": valid, "label": np.broadcast_to(label, valid.shape).astype(np.uint8),
            "gt_label": np.broadcast_to(label, valid.shape).astype(np.uint8)}


def test_xyz_encoding_round_trip_and_range():
    xyz = np.random.default_rng(0).uniform(-300, 900, (10, 10, 3))
    valid = np.ones((10, 10), bool)
    valid[0, 0] = False
    back = ds.decode_xyz(ds.encode_xyz(xyz, valid))
    assert np.abs(back[valid] - xyz[valid]).max() <= ds.XYZ_UNIT_MM / 2 + 1e-4
    assert np.all(back[0, 0] == 0)
    with pytest.raises(ds.DatasetError, match="int16 range"):
        ds.encode_xyz(np.full((2, 2, 3), 5000.0), np.ones((2, 2), bool))


def test_crop_capture_stays_inside_the_image():
    H, W = 360, 640
    a = np.zeros((H, W, 3), np.float32)
    b = np.zeros((H, W), bool)
    *_, origin = ds.crop_capture(a, b, b.astype(np.uint8), b.astype(np.uint8), np.array([5.0, 630.0]))
    assert tuple(origin) == (0, W - 160)
    *_, origin = ds.crop_capture(a, b, b.astype(np.uint8), b.astype(np.uint8), np.array([200.0, 300.0]))
    assert tuple(origin) == (120, 220)


def test_shard_round_trip_and_corruption(tmp_path):
    rec = {k: np.zeros(shape if shape is not None else (36, 64, 3), dtype) for k, (dtype, shape) in ds.SHARD_KEYS.items()}
    rec["centre_rc"] = np.array([1.5, 2.5], np.float32)
    p = tmp_path / "s.npz"
    ds.write_shard(p, [rec, rec])
    back = ds.read_shard(p)
    assert back["xyz"].shape == (2, 160, 160, 3) and np.all(back["centre_rc"][1] == [1.5, 2.5])
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(ds.DatasetError, match="corrupt or truncated"):
        ds.read_shard(p)
    with pytest.raises(ds.DatasetError, match="index.json missing"):
        ds.load_dataset(tmp_path)


def test_augmentation_table_and_splits():
    t = ds.augmentation_table(20, 100, seed=0)
    assert len(t["capture"]) == 100
    assert np.all(t["capture"][:20] == np.arange(20)) and not t["hflip"][:20].any() and np.all(t["scale"][:20] == 1)
    assert t["scale"].min() >= 0.9 and t["scale"].max() <= 1.1 and set(np.unique(t["rot_k"])) <= {-1, 0, 1}
    session = np.repeat(np.arange(5), 4)
    pose = np.tile(np.arange(4), 5)
    sp = ds.split_samples(t, session, pose, mode="random")
    assert [len(sp[k]) for k in ("train", "val", "test")] == [60, 20, 20]
    assert len(np.unique(np.concatenate(list(sp.values())))) == 100
    sp = ds.split_samples(t, session, pose, mode="session")
    groups = {k: set(session[t["capture"][v]]) for k, v in sp.items()}
    assert not (groups["train"] & groups["val"]) and not (groups["train"] & groups["test"]) and not (groups["val"] & groups["test"])
    with pytest.raises(ds.DatasetError, match="split mode"):
        ds.split_samples(t, session, pose, mode="nope")


@pytest.mark.parametrize("hf,vf,rk", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, -1), (1, 1, 1), (1, 0, -1)])
def test_fast_augmentation_equals_composed_transforms(hf, vf, rk):
    d = _fake_data(1)
    lab = np.stack([d["label"][0], d["gt_label"][0]], -1)
    args = (jnp.bool_(hf), jnp.bool_(vf), jnp.int32(rk), jnp.float32(1.07))
    origin = jnp.array([7, 21], jnp.int32)
    fast = ds._augment_one(jnp.asarray(d["xyz"][0]), jnp.asarray(d["valid"][0]), jnp.asarray(lab), *args, origin, 128)

    # the reference crops with a key; use a crop-free reference on the pre-cut window instead
    from mreg.data import transforms as tf

    win = {"xyz": jnp.asarray(ds.decode_xyz(d["xyz"][0][7:135, 21:149])), "valid": jnp.asarray(d["valid"][0][7:135, 21:149]),
           "label": jnp.asarray(lab[7:135, 21:149])}
    if hf:
        win = tf.hflip(win)
    if vf:
        win = tf.vflip(win)
    if rk:
        win = tf.rot90(win, rk)
    win = tf.scale_jitter(win, 1.07)
    np.testing.assert_allclose(fast["xyz"], win["xyz"], atol=1e-4)
    assert np.array_equal(fast["valid"], win["valid"]) and np.array_equal(fast["label"], win["label"])


def test_loader_order_is_a_pure_function_of_seed_and_epoch_and_resumes():
    d = _fake_data(6)
    t = ds.augmentation_table(6, 24, seed=1)
    ids = np.arange(24)
    full = list(ds.segmenter_batches(d, t, ids, 4, seed=3, epoch=2))
    again = list(ds.segmenter_batches(d, t, ids, 4, seed=3, epoch=2, start_step=4))
    assert len(full) == 6 and len(again) == 2
    for a, b in zip(full[4:], again):
        np.testing.assert_array_equal(a["xyz"], b["xyz"])
    other = next(ds.segmenter_batches(d, t, ids, 4, seed=3, epoch=3))
    assert not np.array_equal(other["xyz"], full[0]["xyz"])
    assert full[0]["xyz"].shape == (4, 128, 128, 3) and full[0]["label"].dtype == jnp.float32


def test_bad_captures_are_skipped_with_a_reason():
    from mreg.config import load_config

    cfg = load_config("mreg/configs/dataset.py")
    frame = {"rgb": np.zeros((360, 640, 3), np.uint8), "xyz": np.zeros((360, 640, 3), np.float32),
             "valid": np.zeros((360, 640), bool), "label": np.zeros((360, 640), np.uint8), "K": np.eye(3),
             "T_cam_femur": np.eye(4), "timestamp_s": np.float64(0), "T_tracker_camMarker": np.eye(4),
             "T_tracker_femurMarker": np.eye(4)}
    assert capture_to_record(frame, np.zeros((10, 3)), np.eye(4), cfg) == (None, "no_valid_depth")
    bad = dict(frame, xyz=frame["xyz"].astype(np.float64))
    assert capture_to_record(bad, np.zeros((10, 3)), np.eye(4), cfg) == (None, "corrupt_frame")
    far = dict(frame, valid=np.ones((360, 640), bool), xyz=np.full((360, 640, 3), 500.0, np.float32))
    rec, why = capture_to_record(far, np.zeros((50, 3)), np.eye(4), cfg)
    assert rec is None and why in ("labelling_failed", "empty_label")


@pytest.mark.slow
def test_make_dataset_small_run_resumes_without_duplicates(tmp_path):
    out = tmp_path / "ds"
    common = ["make-dataset", "--out", str(out), "--config.n_sessions=2", "--config.poses_per_session=2",
              "--config.n_samples=10", "--config.workers=1", "--config.tracker.probe_points=600"]
    assert cli.main(common[:3] + ["--config.n_sessions=1"] + common[4:]) == 0  # "interrupted" after session 0
    first = json.loads((out / "results.json").read_text())
    assert cli.main(common) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["resumed_sessions"] == 1 and res["n_sessions"] == 2
    assert res["n_captures"] + res["skipped"]["total"] == 4
    assert res["n_captures"] >= first["n_captures"]
    for k in ("n_captures", "n_samples", "auto_label_iou_mean", "skipped"):
        assert k in res
    data = ds.load_dataset(out)
    assert len(data["xyz"]) == res["n_captures"]
    assert len({(int(s), int(p)) for s, p in zip(data["session"], data["camera_pose_id"])}) == res["n_captures"]
    assert 0.5 < res["auto_label_iou_mean"] <= 1.0


@pytest.mark.slow
def test_make_dataset_on_ray_stores_the_same_shards_as_local_processes(tmp_path):
    pytest.importorskip("ray")
    common = ["--config.n_sessions=2", "--config.poses_per_session=1", "--config.n_samples=2",
              "--config.workers=2", "--config.tracker.probe_points=600", "--config.labelling.average_frames=2"]
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert cli.main(["make-dataset", "--out", str(local), *common]) == 0
    assert cli.main(["make-dataset", "--out", str(on_ray), *common, "--config.executor=ray"]) == 0
    res = json.loads((on_ray / "results.json").read_text())
    assert res["executor"] == "ray" and res["n_sessions"] == 2
    a, b = ds.load_dataset(local), ds.load_dataset(on_ray)
    assert a.keys() == b.keys() and len(a["xyz"]) == res["n_captures"] > 0
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_unknown_executor_is_a_clear_error():
    from mreg.data.executors import ExecutorError, run_sessions

    with pytest.raises(ExecutorError, match="executor must be one of"):
        run_sessions(print, print, [(1,)], executor="slurm")
