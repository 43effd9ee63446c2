"""train/evaluate commands: config selection by network, end-to-end tiny runs, localiser input prep."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from mreg.config import ConfigError, load_config
from mreg.configs import CONFIGS_DIR
from mreg.train import commands


def _parser():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default=str(CONFIGS_DIR / "train_segmenter.py"))
    commands.add_network_arg(p)
    return p


def test_network_positional_picks_the_default_config():
    assert _parser().parse_args(["localiser"]).config == str(CONFIGS_DIR / "train_localiser.py")
    assert _parser().parse_args(["segmenter"]).config == str(CONFIGS_DIR / "train_segmenter.py")
    assert _parser().parse_args(["localiser", "--config", "x.py"]).config == "x.py"
    assert _parser().parse_args(["--config", "x.py", "localiser"]).config == "x.py"


@pytest.mark.parametrize("name", ["train_segmenter.py", "train_localiser.py", "sweep.py"])
def test_configs_build_tasks(name):
    """Every setting the task holds is the config's value (the config files are the one home of the defaults)."""
    from mreg.train import steps

    cfg = load_config(CONFIGS_DIR / name)
    task = steps.make_task(cfg, 1000)
    assert task.kind == cfg.task and task.loss_kind == cfg.loss.kind
    assert task.steps_per_epoch == 1000 // cfg.train.batch_size
    assert (task.monitor, task.monitor_mode, task.ema_decay) == (cfg.train.monitor, cfg.train.monitor_mode,
                                                                 cfg.train.ema_decay)
    assert task.augment == cfg.augment.to_dict()
    for field, value in cfg.model.items():
        if field != "architecture":
            assert getattr(task.model, field) == (tuple(value) if isinstance(value, (list, tuple)) else value), field
    if cfg.task == "segmenter":
        assert task.input_shape(2) == (2, cfg.augment.crop_size, cfg.augment.crop_size, cfg.model.in_channels)
        assert task.stored_size == cfg.data.stored_size
        pretrain = cfg.loss.relu_pretrain_epochs * task.steps_per_epoch if cfg.loss.kind == "paper_mse" else 0
        assert {k: float(v) for k, v in task.hparams.items()} == {
            "relu_pretrain_steps": pretrain, "bce_weight": cfg.loss.bce_weight, "dice_weight": cfg.loss.dice_weight}
    else:
        assert task.input_shape(2) == (2,) + tuple(cfg.data.input_hw) + (3,)
        assert {k: float(v) for k, v in task.hparams.items()} == {"js_weight": cfg.loss.js_weight,
                                                                 "js_sigma_px": cfg.loss.js_sigma_px}


def test_a_missing_config_key_is_an_error():
    from mreg.train import steps

    cfg = load_config(CONFIGS_DIR / "train_segmenter.py")
    del cfg.train["ema_decay"]
    with pytest.raises(AttributeError, match="ema_decay"):
        steps.make_task(cfg)


def test_a_model_override_reaches_the_network():
    import jax

    from mreg.train import steps

    cfg = load_config(CONFIGS_DIR / "train_segmenter.py", ["model.base_width=6", "model.depth=2", "model.in_channels=4"])
    task = steps.make_task(cfg)
    params = jax.eval_shape(lambda: steps.init_state(task, 0)).params
    assert params["down0"]["conv0"]["kernel"].shape == (3, 3, 4, 6)  # 4 input channels, width 6
    assert params["bottom"]["conv0"]["kernel"].shape == (3, 3, 12, 24)  # depth 2: 6-12, bottom 24
    assert "down2" not in params
    loc = steps.make_task(load_config(CONFIGS_DIR / "train_localiser.py", ["model.widths=(4, 8, 8, 8, 6)"]))
    assert jax.eval_shape(lambda: steps.init_state(loc, 0)).params["conv4"]["kernel"].shape == (3, 3, 8, 6)


def test_prepare_localiser_arrays_moves_the_centre_with_the_pixels():
    rgb = np.zeros((1, 40, 60, 3), np.uint8)
    rgb[0, 20:24, 30:34] = 200  # a 4x4 block, centre (21.5, 31.5)
    out = commands.prepare_localiser_arrays(rgb, np.array([[21.5, 31.5]]), crop_hw=(32, 48), downscale=2)
    assert out["rgb"].shape == (1, 16, 24, 3)
    r, c = out["centre_rc"][0]
    m = out["rgb"][0, ..., 0].astype(float)
    rr, cc = np.nonzero(m)
    np.testing.assert_allclose([r, c], [np.average(rr, weights=m[rr, cc]), np.average(cc, weights=m[rr, cc])])


def test_network_must_match_config():
    cfg = load_config(CONFIGS_DIR / "train_localiser.py")
    with pytest.raises(ConfigError, match="task 'localiser' but the command asks for 'segmenter'"):
        commands.train_cmd(cfg, Path("/nonexistent"), argparse.Namespace(network="segmenter"))


TINY_SEG = ["model.base_width=4", "model.depth=1", "train.batch_size=4", "train.eval_batch_size=8",
            "train.epochs=1", "data.source='synthetic'", "data.n_synthetic=20", "data.stored_size=24",
            "augment.crop_size=16", "train.progress=False", "train.ckpt_every_steps=0",
            "loss.relu_pretrain_epochs=0", "eval.n_images=6", "eval.source=synthetic"]


@pytest.mark.slow
def test_train_then_evaluate_segmenter(tmp_path):
    from mreg.config import to_dict
    from mreg.models import model_signature
    from mreg.train import checkpoint, loop, steps

    cfg = load_config(CONFIGS_DIR / "train_segmenter.py", TINY_SEG)
    args = argparse.Namespace(network="segmenter")
    r = commands.train_cmd(cfg, tmp_path / "run", args)
    assert {"weighted_iou", "weighted_pa", "iou", "pa", "precision", "recall"} <= set(r)
    assert r["task"] == "segmenter" and r["epochs_run"] == 1 and r["n_train"] == 12 and r["n_test"] == 4
    ckpt = tmp_path / "run" / "checkpoints"
    # the checkpoint holds the resolved config (the overrides in it) and the model's signature
    saved = json.loads((ckpt / "config.json").read_text())
    assert saved == to_dict(cfg)
    assert saved["model"]["base_width"] == 4 and saved["augment"]["crop_size"] == 16
    assert json.loads((ckpt / "signature.json").read_text()) == model_signature(cfg.model.to_dict())
    assert to_dict(checkpoint.read_config(ckpt)) == to_dict(cfg)
    # restore round trip: the best state, evaluated on the test split again, gives the reported metrics
    task, state, _ = loop.load_trained(ckpt)
    assert int(state.step) == r["best_step"] and task.model.base_width == 4
    test = loop.summarize_task(task, loop.evaluate_arrays(task, steps.make_eval_step(task), state,
                                                    commands.training_data(cfg)["test"], cfg.train.eval_batch_size))
    for k in ("weighted_iou", "iou", "precision", "recall"):
        assert test[k] == pytest.approx(r[k], rel=1e-6, abs=1e-7), k
    ev_cfg = load_config(CONFIGS_DIR / "train_segmenter.py", TINY_SEG + [f"eval.checkpoint='{tmp_path / 'run' / 'checkpoints'}'"])
    e = commands.evaluate_cmd(ev_cfg, tmp_path / "ev", args)
    assert e["n_images"] == 6 and 0 <= e["weighted_iou"] <= 1 and e["step"] == r["best_step"]
    assert set(json.loads((tmp_path / "run" / "results.json").read_text())) >= set(r) - {"history"}


@pytest.mark.slow
def test_evaluate_localiser_reports_full_resolution_pixels(tmp_path):
    over = ["model.widths=(4, 8, 8, 8, 4)", "train.batch_size=4", "train.eval_batch_size=4", "train.epochs=1",
            "data.source='synthetic'", "data.n_synthetic=16", "data.input_hw=(48, 80)", "data.downscale=2",
            "train.progress=False", "train.ckpt_every_steps=0", "eval.n_images=4", "eval.source=synthetic"]
    cfg = load_config(CONFIGS_DIR / "train_localiser.py", over)
    r = commands.train_cmd(cfg, tmp_path / "run", argparse.Namespace(network="localiser"))
    assert r["loc_error_px_mean"] == pytest.approx(2 * r["loc_error_input_px_mean"])
    ev = load_config(CONFIGS_DIR / "train_localiser.py", over + [f"eval.checkpoint='{tmp_path / 'run' / 'checkpoints'}'"])
    e = commands.evaluate_cmd(ev, tmp_path / "ev", argparse.Namespace(network="localiser"))
    assert {"loc_error_px_mean", "loc_error_px_sd"} <= set(e) and e["n_images"] == 4


def test_a_checkpoint_config_without_a_newer_key_reads_complete(tmp_path):
    """read_config fills the keys an older checkpoint lacks from the current defaults, keeps the saved ones,
    and locks the result."""
    from mreg.config import to_dict
    from mreg.train import checkpoint

    saved = to_dict(load_config(CONFIGS_DIR / "train_segmenter.py", ["model.base_width=4", "optim.lr=0.01"]))
    del saved["train"]["ema_decay"], saved["augment"]["photometric"], saved["eval"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    cfg = checkpoint.read_config(tmp_path)
    default = load_config(CONFIGS_DIR / "train_segmenter.py")
    assert cfg.train.ema_decay == default.train.ema_decay == 0.0
    assert cfg.augment.photometric is True and cfg.eval.to_dict() == default.eval.to_dict()
    assert cfg.model.base_width == 4 and cfg.optim.lr == 0.01  # saved values kept
    assert set(cfg.to_dict()) == set(default.to_dict())
    with pytest.raises(AttributeError, match="locked"):
        cfg.train.new_key = 1
    (tmp_path / "config.json").write_text(json.dumps(dict(saved, task="resnet")))
    with pytest.raises(checkpoint.CheckpointError, match="task"):
        checkpoint.read_config(tmp_path)


def _tiny_dataset(directory, n=10):
    """A dataset folder of n captures whose automatic labels differ from the simulator's."""
    from mreg.data import dataset

    rng = np.random.default_rng(0)
    recs = []
    for i in range(n):
        rec = {k: np.zeros(shape if shape is not None else (180, 220, 3), dtype) for k, (dtype, shape) in dataset.SHARD_KEYS.items()}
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
    dataset.write_shard(directory / "shards" / "shard_00000.npz", recs)
    (directory / "index.json").write_text(json.dumps({"shards": ["shard_00000.npz"]}))


def test_training_data_labels_auto_or_ground_truth(tmp_path):
    _tiny_dataset(tmp_path / "ds")
    over = [f"data.dir='{tmp_path / 'ds'}'"]
    auto = commands.training_data(load_config(CONFIGS_DIR / "train_segmenter.py", over))
    gt = commands.training_data(load_config(CONFIGS_DIR / "train_segmenter.py", over + ["data.labels='ground_truth'"]))
    from mreg.data import dataset

    ds = dataset.load_dataset(tmp_path / "ds")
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
        commands.training_data(load_config(CONFIGS_DIR / "train_segmenter.py", over + ["data.labels='oracle'"]))
