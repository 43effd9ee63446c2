"""train/evaluate commands: config selection by network, end-to-end tiny runs, localiser input prep."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from mreg.config import ConfigError, load_config
from mreg.configs import CONFIGS_DIR
from mreg.train import commands as Cm


def _parser():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default=str(CONFIGS_DIR / "train_segmenter.py"))
    Cm.add_network_arg(p)
    return p


def test_network_positional_picks_the_default_config():
    assert _parser().parse_args(["localiser"]).config == str(CONFIGS_DIR / "train_localiser.py")
    assert _parser().parse_args(["segmenter"]).config == str(CONFIGS_DIR / "train_segmenter.py")
    assert _parser().parse_args(["localiser", "--config", "x.py"]).config == "x.py"
    assert _parser().parse_args(["--config", "x.py", "localiser"]).config == "x.py"


@pytest.mark.parametrize("name", ["train_segmenter.py", "train_localiser.py", "sweep.py"])
def test_configs_build_tasks(name):
    from mreg.train import steps as St

    cfg = load_config(CONFIGS_DIR / name)
    task = St.make_task(cfg, 1000)
    assert task.kind == cfg.task


def test_prepare_localiser_arrays_moves_the_centre_with_the_pixels():
    rgb = np.zeros((1, 40, 60, 3), np.uint8)
    rgb[0, 20:24, 30:34] = 200  # a 4x4 block, centre (21.5, 31.5)
    out = Cm.prepare_localiser_arrays(rgb, np.array([[21.5, 31.5]]), crop_hw=(32, 48), downscale=2)
    assert out["rgb"].shape == (1, 16, 24, 3)
    r, c = out["centre_rc"][0]
    m = out["rgb"][0, ..., 0].astype(float)
    rr, cc = np.nonzero(m)
    np.testing.assert_allclose([r, c], [np.average(rr, weights=m[rr, cc]), np.average(cc, weights=m[rr, cc])])


def test_network_must_match_config():
    cfg = load_config(CONFIGS_DIR / "train_localiser.py")
    with pytest.raises(ConfigError, match="task 'localiser' but the command asks for 'segmenter'"):
        Cm.train_cmd(cfg, Path("/nonexistent"), argparse.Namespace(network="segmenter"))


TINY_SEG = ["model.base_width=4", "model.depth=1", "train.batch_size=4", "train.eval_batch_size=8",
            "train.epochs=1", "data.source='synthetic'", "data.n_synthetic=20", "data.stored_size=24",
            "augment.crop_size=16", "train.progress=False", "train.ckpt_every_steps=0",
            "loss.relu_pretrain_epochs=0", "eval.n_images=6", "eval.source=synthetic"]


@pytest.mark.slow
def test_train_then_evaluate_segmenter(tmp_path):
    cfg = load_config(CONFIGS_DIR / "train_segmenter.py", TINY_SEG)
    args = argparse.Namespace(network="segmenter")
    r = Cm.train_cmd(cfg, tmp_path / "run", args)
    assert {"weighted_iou", "weighted_pa", "iou", "pa", "precision", "recall"} <= set(r)
    assert (tmp_path / "run" / "checkpoints" / "signature.json").is_file()
    ev_cfg = load_config(CONFIGS_DIR / "train_segmenter.py", TINY_SEG + [f"eval.checkpoint='{tmp_path / 'run' / 'checkpoints'}'"])
    e = Cm.evaluate_cmd(ev_cfg, tmp_path / "ev", args)
    assert e["n_images"] == 6 and 0 <= e["weighted_iou"] <= 1 and e["step"] == r["best_step"]
    assert set(json.loads((tmp_path / "run" / "results.json").read_text())) >= set(r) - {"history"}


@pytest.mark.slow
def test_evaluate_localiser_reports_full_resolution_pixels(tmp_path):
    over = ["model.widths=(4, 8, 8, 8, 4)", "train.batch_size=4", "train.eval_batch_size=4", "train.epochs=1",
            "data.source='synthetic'", "data.n_synthetic=16", "data.input_hw=(48, 80)", "data.downscale=2",
            "train.progress=False", "train.ckpt_every_steps=0", "eval.n_images=4", "eval.source=synthetic"]
    cfg = load_config(CONFIGS_DIR / "train_localiser.py", over)
    r = Cm.train_cmd(cfg, tmp_path / "run", argparse.Namespace(network="localiser"))
    assert r["loc_error_px_mean"] == pytest.approx(2 * r["loc_error_input_px_mean"])
    ev = load_config(CONFIGS_DIR / "train_localiser.py", over + [f"eval.checkpoint='{tmp_path / 'run' / 'checkpoints'}'"])
    e = Cm.evaluate_cmd(ev, tmp_path / "ev", argparse.Namespace(network="localiser"))
    assert {"loc_error_px_mean", "loc_error_px_sd"} <= set(e) and e["n_images"] == 4


def _tiny_dataset(directory, n=10):
    """A dataset folder of n captures whose automatic labels differ from the simulator's."""
    from mreg.data import dataset as D

    rng = np.random.default_rng(0)
    recs = []
    for i in range(n):
        rec = {k: np.zeros(shape if shape is not None else (180, 220, 3), dtype) for k, (dtype, shape) in D.SHARD_KEYS.items()}
        rec["rgb"] = rng.integers(0, 256, rec["rgb"].shape, dtype=np.uint8)
        rec["crop_origin"] = np.array([2 * i, 6 * i], np.int32)  # where the 160x160 crop lies in the image
        rec["valid"][:] = True
        rec["valid"][60:70, 60:70] = False  # no depth on part of the femur
        rec["gt_label"][40:120, 40:120] = 1  # femur
        rec["gt_label"][:10] = 4  # soft tissue: not femur
        rec["label"] = (rng.random((160, 160)) < 0.5).astype(np.uint8)
        rec["session"], rec["camera_pose_id"] = np.int32(i), np.int32(0)
        recs.append(rec)
    (directory / "shards").mkdir(parents=True)
    D.write_shard(directory / "shards" / "shard_00000.npz", recs)
    (directory / "index.json").write_text(json.dumps({"shards": ["shard_00000.npz"]}))


def test_training_data_labels_auto_or_ground_truth(tmp_path):
    _tiny_dataset(tmp_path / "ds")
    over = [f"data.dir='{tmp_path / 'ds'}'"]
    auto = Cm.training_data(load_config(CONFIGS_DIR / "train_segmenter.py", over))
    gt = Cm.training_data(load_config(CONFIGS_DIR / "train_segmenter.py", over + ["data.labels='ground_truth'"]))
    from mreg.data import dataset as D

    ds = D.load_dataset(tmp_path / "ds")
    for split in ("train", "val", "test"):
        assert len(gt[split]["label"]) == len(auto[split]["label"]) > 0
        # the simulator's femur class on the valid-depth pixels
        assert all(np.array_equal(m, ((ds["gt_label"][0] == 1) & ds["valid"][0]).astype(np.uint8)) for m in gt[split]["label"])
        assert not any(np.array_equal(m, gt[split]["label"][0]) for m in auto[split]["label"])
        # the 7-channel default gets the colour crop of each capture's window
        for a in (auto[split], gt[split]):
            assert a["rgb"].shape == (len(a["label"]), 160, 160, 3)
            hits = [[np.array_equal(c, img[r:r + 160, q:q + 160]) for img, (r, q) in zip(ds["rgb"], ds["crop_origin"])]
                    for c in a["rgb"]]
            assert all(sum(h) == 1 for h in hits)
    with pytest.raises(ConfigError, match="data.labels must be 'auto' or 'ground_truth'"):
        Cm.training_data(load_config(CONFIGS_DIR / "train_segmenter.py", over + ["data.labels='oracle'"]))
