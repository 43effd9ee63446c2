"""Dataset storage, splits, and `mreg make-dataset` (resume, skips)."""

import json

import numpy as np
import pytest

from mreg import cli
from mreg.data import dataset
from mreg.data.make import capture_to_record


def test_xyz_encoding_round_trip_and_range():
    xyz = np.random.default_rng(0).uniform(-300, 900, (10, 10, 3))
    valid = np.ones((10, 10), bool)
    valid[0, 0] = False
    back = dataset.decode_xyz(dataset.encode_xyz(xyz, valid))
    assert np.abs(back[valid] - xyz[valid]).max() <= dataset.XYZ_UNIT_MM / 2 + 1e-4
    assert np.all(back[0, 0] == 0)
    with pytest.raises(dataset.DatasetError, match="int16 range"):
        dataset.encode_xyz(np.full((2, 2, 3), 5000.0), np.ones((2, 2), bool))


def test_crop_capture_stays_inside_the_image():
    H, W = 360, 640
    a = np.zeros((H, W, 3), np.float32)
    b = np.zeros((H, W), bool)
    *_, origin = dataset.crop_capture(a, b, b.astype(np.uint8), b.astype(np.uint8), np.array([5.0, 630.0]))
    assert tuple(origin) == (0, W - 160)
    *_, origin = dataset.crop_capture(a, b, b.astype(np.uint8), b.astype(np.uint8), np.array([200.0, 300.0]))
    assert tuple(origin) == (120, 220)


def test_shard_round_trip_and_corruption(tmp_path):
    rec = {k: np.zeros(shape if shape is not None else (36, 64, 3), dtype) for k, (dtype, shape) in dataset.SHARD_KEYS.items()}
    rec["centre_rc"] = np.array([1.5, 2.5], np.float32)
    p = tmp_path / "s.npz"
    dataset.write_shard(p, [rec, rec])
    back = dataset.read_shard(p)
    assert back["xyz"].shape == (2, 160, 160, 3) and np.all(back["centre_rc"][1] == [1.5, 2.5])
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(dataset.DatasetError, match="corrupt or truncated"):
        dataset.read_shard(p)
    with pytest.raises(dataset.DatasetError, match="index.json missing"):
        dataset.load_dataset(tmp_path)


def test_splits():
    session = np.repeat(np.arange(5), 4)
    pose = np.tile(np.arange(4), 5)
    sp = dataset.split_captures(session, pose, (0.6, 0.2, 0.2), mode="random")
    assert [len(sp[k]) for k in ("train", "val", "test")] == [12, 4, 4]
    assert sorted(np.concatenate(list(sp.values()))) == list(range(20))
    sp = dataset.split_captures(session, pose, (0.6, 0.2, 0.2), mode="session")
    groups = {k: set(session[v]) for k, v in sp.items()}
    assert not (groups["train"] & groups["val"]) and not (groups["train"] & groups["test"]) and not (groups["val"] & groups["test"])
    assert [len(groups[k]) for k in ("train", "val", "test")] == [3, 1, 1]
    sp = dataset.split_captures(session, pose, (0.5, 0.25, 0.25), mode="camera_pose", seed=2)
    keys = {k: {(session[i], pose[i]) for i in v} for k, v in sp.items()}
    assert sum(len(v) for v in keys.values()) == 20 and not (keys["train"] & keys["test"])
    with pytest.raises(dataset.DatasetError, match="split mode"):
        dataset.split_captures(session, pose, (0.6, 0.2, 0.2), mode="nope")
    with pytest.raises(dataset.DatasetError, match="summing to 1"):
        dataset.split_captures(session, pose, (0.6, 0.2, 0.3))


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
              "--config.workers=1", "--config.tracker.probe_points=600"]
    assert cli.main(common[:3] + ["--config.n_sessions=1"] + common[4:]) == 0  # "interrupted" after session 0
    first = json.loads((out / "results.json").read_text())
    assert cli.main(common) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["resumed_sessions"] == 1 and res["n_sessions"] == 2
    assert res["n_captures"] + res["skipped"]["total"] == 4
    assert res["n_captures"] >= first["n_captures"]
    for k in ("n_captures", "auto_label_iou_mean", "skipped"):
        assert k in res
    index = json.loads((out / "index.json").read_text())
    assert index["n_captures"] == res["n_captures"] and index["image_size"] == [640, 360]
    data = dataset.load_dataset(out)
    assert len(data["xyz"]) == res["n_captures"]
    assert len({(int(s), int(p)) for s, p in zip(data["session"], data["camera_pose_id"])}) == res["n_captures"]
    assert 0.5 < res["auto_label_iou_mean"] <= 1.0


@pytest.mark.slow
def test_make_dataset_on_ray_stores_the_same_shards_as_local_processes(tmp_path):
    pytest.importorskip("ray")
    common = ["--config.n_sessions=2", "--config.poses_per_session=1",
              "--config.workers=2", "--config.tracker.probe_points=600", "--config.labelling.average_frames=2"]
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert cli.main(["make-dataset", "--out", str(local), *common]) == 0
    assert cli.main(["make-dataset", "--out", str(on_ray), *common, "--config.executor=ray"]) == 0
    res = json.loads((on_ray / "results.json").read_text())
    assert res["executor"] == "ray" and res["n_sessions"] == 2
    a, b = dataset.load_dataset(local), dataset.load_dataset(on_ray)
    assert a.keys() == b.keys() and len(a["xyz"]) == res["n_captures"] > 0
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_unknown_executor_is_a_clear_error():
    from mreg.data.executors import ExecutorError, run_sessions

    with pytest.raises(ExecutorError, match="executor must be one of"):
        run_sessions(print, print, [(1,)], executor="slurm")
