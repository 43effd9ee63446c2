"""Training machinery: losses against NumPy, data order, exact resume, early stopping, checkpoints,
mismatch errors, and that training actually fits the synthetic data."""

import json

import numpy as np
import jax
import jax.numpy as jnp
import ml_collections as mlc
import pytest

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR
from mreg.models import ModelMismatchError
from mreg.train import checkpoint
from mreg.train import loop
from mreg.train import steps
from mreg.train import synthetic


def configured(name, settings):
    """The shipped config ``name`` with ``settings`` ({"a.b": value}) applied."""
    cfg = load_config(CONFIGS_DIR / f"{name}.py")
    cfg.update_from_flattened_dict(settings)
    return cfg


# a U-Net small enough for the CPU tests; every other key keeps the value of train_segmenter.py
SEG_TEST = {"model.base_width": 4, "model.depth": 2, "model.in_channels": 4, "model.dropout": 0.1,
            "loss.kind": "paper_mse", "loss.relu_pretrain_epochs": 1, "optim.lr": 3e-3, "optim.warmup_steps": 0,
            "optim.end_factor": 0.1, "optim.clip_norm": 0.0, "train.batch_size": 4, "train.eval_batch_size": 8,
            "train.epochs": 3, "train.patience": 0, "train.data_seed": 1, "train.ckpt_every_steps": 2,
            "train.log_every_steps": 1, "data.stored_size": 40, "augment.crop_size": 32}


def seg_cfg(**over):
    return configured("train_segmenter", dict(SEG_TEST, **over))


@pytest.fixture(scope="module")
def seg_data():
    return synthetic.split(synthetic.segmenter_arrays(22, 40, 0), (10 / 22, 6 / 22, 6 / 22))


# ----------------------------------------------------------------------------- losses

def test_paper_mse_relu_pretraining_then_sigmoid():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 5, 5)).astype(np.float32) * 3
    y = (rng.random((2, 5, 5)) > 0.5).astype(np.float32)
    hp = {"relu_pretrain_steps": jnp.float32(10), "bce_weight": 1.0, "dice_weight": 1.0}
    pre = steps.segmenter_loss("paper_mse", logits, y, hp, jnp.int32(9))
    post = steps.segmenter_loss("paper_mse", logits, y, hp, jnp.int32(10))
    np.testing.assert_allclose(pre, np.mean((np.maximum(logits, 0) - y) ** 2), rtol=1e-6)
    np.testing.assert_allclose(post, np.mean((1 / (1 + np.exp(-logits)) - y) ** 2), rtol=1e-6)


def test_bce_dice_matches_numpy():
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(3, 4, 6)).astype(np.float32)
    y = (rng.random((3, 4, 6)) > 0.6).astype(np.float32)
    hp = {"relu_pretrain_steps": jnp.float32(0), "bce_weight": jnp.float32(0.7), "dice_weight": jnp.float32(0.3)}
    got = steps.segmenter_loss("bce_dice", logits, y, hp, jnp.int32(0))
    p = 1 / (1 + np.exp(-logits.astype(np.float64)))
    bce = -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))
    dice = (2 * (p * y).sum((1, 2)) + 1) / (p.sum((1, 2)) + y.sum((1, 2)) + 1)
    np.testing.assert_allclose(got, 0.7 * bce + 0.3 * np.mean(1 - dice), rtol=1e-5)


# a small localiser at a constant learning rate, without weight averaging or the warp
LOC_TEST = {"model.widths": (8, 16, 16, 16, 8), "model.dropout": 0.0, "optim.lr": 3e-3, "optim.weight_decay": 0.0,
            "optim.schedule": "constant", "optim.warmup_steps": 0, "optim.clip_norm": 0.0, "train.batch_size": 8,
            "train.eval_batch_size": 8, "train.epochs": 1, "train.patience": 0, "train.ckpt_every_steps": 0,
            "train.log_every_steps": 10, "train.ema_decay": 0.0, "data.input_hw": (48, 80), "data.downscale": 1,
            "augment.brightness": 0.1, "augment.contrast": 0.1, "augment.saturation": 0.1, "augment.shift_px": 0.0,
            "augment.scale_min": 1.0, "augment.scale_max": 1.0, "augment.rot_deg": 0.0}


def _loc_task(kind, **loss):
    cfg = configured("train_localiser", dict(LOC_TEST, **{"loss.kind": kind}, **{f"loss.{k}": v for k, v in loss.items()}))
    return cfg, steps.make_task(cfg, 8)


def test_localiser_losses_by_kind():
    a = jnp.array([[0.0, 0.0], [1.0, 1.0]])
    b = jnp.array([[3.0, 4.0], [1.0, 1.0]])
    heat = jnp.full((2, 3, 5), 1 / 15)
    _, sq = _loc_task("sq_distance")
    assert float(steps.localiser_loss(sq, (a, heat), b, sq.hparams)) == pytest.approx(12.5)
    _, dist = _loc_task("distance")
    assert float(steps.localiser_loss(dist, (a, heat), b, dist.hparams)) == pytest.approx((np.sqrt(26) - 1) / 2)
    _, js = _loc_task("distance_js", js_weight=0.5, js_sigma_px=8.0)
    assert set(js.hparams) == {"js_weight", "js_sigma_px"} and sq.hparams == {}
    from mreg.models.localiser import position_map
    from mreg.train import losses
    pos = jnp.asarray(position_map(48, 80, (0, 1)))
    assert pos.shape[:2] == (3, 5)
    want = (np.sqrt(26) - 1) / 2 + 0.5 * float(losses.heatmap_js_loss(heat, pos, b, 8.0))
    assert float(steps.localiser_loss(js, (a, heat), b, js.hparams)) == pytest.approx(want, rel=1e-6)
    with pytest.raises(steps.TrainConfigError, match="localiser loss.kind"):
        _loc_task("l1")


def test_schedule_factor_cosine_and_warmup():
    f = steps.schedule_factor("cosine", 110, warmup_steps=10, end_factor=0.1)
    assert float(f(0)) == pytest.approx(0.1)
    assert float(f(9)) == pytest.approx(1.0)
    assert float(f(10)) == pytest.approx(1.0)
    assert float(f(60)) == pytest.approx(0.55)
    assert float(f(110)) == pytest.approx(0.1)


# ----------------------------------------------------------------------------- data order

def test_batches_order_is_pure_function_of_seed_and_epoch():
    arr = {"a": np.arange(23), "b": np.arange(23) * 10}
    run = lambda **kw: [b["a"].tolist() for b, _ in loop.batches_from_arrays(arr, 5, **kw)]
    e0 = run(seed=3, epoch=0)
    assert e0 == run(seed=3, epoch=0)
    assert e0 != run(seed=3, epoch=1) and e0 != run(seed=4, epoch=0)
    assert len(e0) == 4 and len(set(sum(e0, []))) == 20  # drop remainder, no repeats
    assert run(seed=3, epoch=0, start_batch=2) == e0[2:]
    batches = list(loop.batches_from_arrays(arr, 5, shuffle=False, drop_remainder=False))
    assert [n for _, n in batches] == [5, 5, 5, 5, 3]
    assert batches[-1][0]["a"].tolist() == [20, 21, 22, 22, 22]
    assert all((b["b"] == b["a"] * 10).all() for b, _ in batches)


# ----------------------------------------------------------------------------- loop

def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


@pytest.mark.slow
def test_resume_after_interruption_is_exact(seg_data, tmp_path):
    cfg = seg_cfg()
    full = loop.train(cfg, seg_data, tmp_path / "full", progress=False)
    part = loop.train(cfg, seg_data, tmp_path / "part", progress=False, stop_after_steps=5)
    assert part == {"interrupted_at_step": 5}  # killed after step 5; last checkpoint is step 4
    resumed = loop.train(cfg, seg_data, tmp_path / "part", progress=False)
    task = steps.make_task(cfg, 10)
    tmpl = steps.init_state(task, 0)
    a, ma = checkpoint.restore(tmp_path / "full" / "checkpoints", tmpl, "latest")
    b, mb = checkpoint.restore(tmp_path / "part" / "checkpoints", tmpl, "latest")
    assert int(a.step) == int(b.step) == 6
    for x, y in zip(_leaves(a), _leaves(b)):  # params, batch stats, Adam moments, rng, step
        np.testing.assert_array_equal(x, y)
    assert ma["history"] == mb["history"]
    for k in ("weighted_iou", "iou", "pa", "precision", "recall", "best_step"):
        assert resumed[k] == full[k]
    log = [json.loads(s) for s in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert {"event": "resume", "step": 4} in log
    full_log = [r for r in map(json.loads, (tmp_path / "full" / "metrics.jsonl").read_text().splitlines())
                if r["event"] == "train"]
    part_log = [r for r in log if r["event"] == "train" and r["step"] > 5]
    for r in part_log:  # the replayed steps after the interruption log the same losses
        assert r == next(f for f in full_log if f["step"] == r["step"])
    res = json.loads((tmp_path / "full" / "results.json").read_text())
    assert set(steps.SEG_METRICS) <= set(res) and res["epochs_run"] == 3


@pytest.mark.slow
def test_early_stopping_and_best_checkpoint(seg_data, tmp_path):
    cfg = seg_cfg(**{"optim.lr": 0.0, "train.patience": 1, "train.epochs": 5, "loss.relu_pretrain_epochs": 0})
    r = loop.train(cfg, seg_data, tmp_path, progress=False)
    # lr 0: the weights never change, so epoch 2 does not improve on epoch 1 and patience 1 stops
    assert r["stopped_early"] and r["epochs_run"] == 2 and r["best_epoch"] == 1
    assert r["best_step"] == 2 and r["steps"] == 4
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints" / "best").iterdir() if p.name.isdigit()) == [2]


@pytest.mark.slow
def test_training_fits_synthetic_segmenter(seg_data, tmp_path):
    """A tiny U-Net with the BCE+Dice loss learns the dome: test IoU well above chance."""
    cfg = seg_cfg(**{"loss.kind": "bce_dice", "train.epochs": 6, "optim.lr": 1e-2, "train.ckpt_every_steps": 0})
    r = loop.train(cfg, seg_data, tmp_path, progress=False)
    first = r["history"][0]["weighted_iou"]
    assert r["best_val"] > first + 0.1
    assert r["iou"] > 0.5


# ----------------------------------------------------------------------------- errors

@pytest.mark.slow
def test_checkpoint_of_another_width_names_the_field(tmp_path):
    cfg = seg_cfg()
    task = steps.make_task(cfg)
    ck = checkpoint.Checkpointer(tmp_path, cfg)
    ck.save_best(steps.init_state(task, 0), {"epochs_done": 0})
    ck.close()
    other = seg_cfg(**{"model.base_width": 8})
    tmpl = jax.eval_shape(lambda: steps.init_state(steps.make_task(other), 0))
    with pytest.raises(ModelMismatchError, match="base_width: expected 8, checkpoint .* has 4"):
        checkpoint.restore(tmp_path, tmpl, "best", expected_signature=checkpoint.model_cfg_signature(other.model))
    with pytest.raises(ModelMismatchError, match="base_width"):
        checkpoint.Checkpointer(tmp_path, other)  # resuming into the folder of another model
    loc = mlc.ConfigDict({"model": {"architecture": "localiser", "widths": (4, 8, 8, 8, 4), "dropout": 0.0,
                                    "pool_after": (0, 1)}})
    with pytest.raises(ModelMismatchError, match="architecture: expected 'localiser'"):
        checkpoint.restore(tmp_path, tmpl, "best", expected_signature=checkpoint.model_cfg_signature(loc.model))
    task2, state2, cfg2 = loop.load_trained(tmp_path)  # rebuilt from the stored config
    assert cfg2.model.base_width == 4 and int(state2.step) == 0


def test_dataset_mismatch_errors(seg_data, tmp_path):
    task = steps.make_task(seg_cfg())
    bad = dict(seg_data["train"], xyz=seg_data["train"]["xyz"].astype(np.float64))
    with pytest.raises(steps.DataMismatchError, match="'xyz' has dtype float64"):
        steps.check_arrays(task, bad)
    with pytest.raises(steps.DataMismatchError, match=r"'valid' has shape \(10, 40, 39\)"):
        steps.check_arrays(task, dict(seg_data["train"], valid=seg_data["train"]["valid"][:, :, :39]))
    with pytest.raises(steps.DataMismatchError, match="no 'label'"):
        steps.check_arrays(task, {k: v for k, v in seg_data["train"].items() if k != "label"})
    cfg = seg_cfg(**{"data.stored_size": 48})
    with pytest.raises(steps.DataMismatchError, match=r"train split 'xyz' has shape \(10, 40, 40, 3\), expected \(N, 48, 48, 3\)"):
        loop.train(cfg, seg_data, tmp_path, progress=False)
    with pytest.raises(steps.TrainConfigError, match="divisible"):
        steps.make_task(seg_cfg(**{"augment.crop_size": 30}))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sq_distance", "distance_js"])
def test_localiser_steps_reduce_error(kind):
    _, task = _loc_task(kind, js_weight=1.0, js_sigma_px=16.0)
    d = synthetic.localiser_arrays(8, (48, 80), 0)
    state = steps.init_state(task, 0)
    step, ev = steps.make_train_step(task), steps.make_eval_step(task)
    e0 = float(np.mean(ev(state, d)["loc_error_px"]))
    for _ in range(40):
        state, m = step(state, d)
    e1 = float(np.mean(ev(state, d)["loc_error_px"]))
    assert np.isfinite(float(m["loss"])) and e1 < 0.6 * e0


# ----------------------------------------------------------------------------- weight averaging

def _ema_loc(decay):
    cfg, _ = _loc_task("distance_js", js_weight=1.0, js_sigma_px=16.0)
    cfg.train.ema_decay = decay
    return cfg, steps.make_task(cfg, 8)


@pytest.mark.slow
def test_moving_average_follows_its_recurrence():
    from mreg.train.state import averaged

    _, task = _ema_loc(0.9)
    d = synthetic.localiser_arrays(8, (48, 80), 0)
    state = steps.init_state(task, 0)
    for a, b in zip(jax.tree_util.tree_leaves(state.ema["params"]), jax.tree_util.tree_leaves(state.params)):
        np.testing.assert_array_equal(a, b)  # starts at the initial weights
    step = steps.make_train_step(task, donate=False)
    want = jax.tree_util.tree_map(np.asarray, {"params": state.params, "batch_stats": state.batch_stats})
    for s in range(1, 5):
        state, _ = step(state, d)
        w = min(0.9, (1 + s) / (10 + s))  # the warm-up weight on the old average
        raw = {"params": state.params, "batch_stats": state.batch_stats}
        want = jax.tree_util.tree_map(lambda e, p: w * e + (1 - w) * np.asarray(p), want, raw)
    for a, b in zip(jax.tree_util.tree_leaves(state.ema), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    ev = averaged(state)
    assert ev.params is state.ema["params"] and ev.batch_stats is state.ema["batch_stats"]
    _, plain = _loc_task("distance")
    s0 = steps.init_state(plain, 0)
    assert s0.ema is None and averaged(s0) is s0
    with pytest.raises(steps.TrainConfigError, match="ema_decay"):
        _ema_loc(1.0)


@pytest.mark.slow
def test_two_call_train_step_equals_one_program():
    _, task = _ema_loc(0.9)
    d = synthetic.localiser_arrays(8, (48, 80), 1)
    split = steps.make_train_step(task, donate=False)
    whole = jax.jit(lambda s, b: steps.train_step(task, s, b))
    a = b = steps.init_state(task, 3)
    for _ in range(2):
        a, ma = split(a, d)
        b, mb = whole(b, d)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(ma["loss"], mb["loss"], rtol=1e-5)


@pytest.mark.slow
def test_training_with_averaging_evaluates_and_ships_the_average(tmp_path):
    cfg, _ = _ema_loc(0.8)
    cfg.train.update(epochs=2, eval_batch_size=8, ckpt_every_steps=0, log_every_steps=1)
    data = synthetic.split(synthetic.localiser_arrays(32, (48, 80), 0), (0.5, 0.25, 0.25))
    r = loop.train(cfg, data, tmp_path, progress=False)
    assert r["ema_decay"] == pytest.approx(0.8) and "loc_error_px_mean" in r["test_without_ema"]
    task, state, saved = loop.load_trained(tmp_path / "checkpoints")
    tmpl = steps.init_state(steps.make_task(saved), 0)
    raw, _ = checkpoint.restore(tmp_path / "checkpoints", tmpl, "best")
    for x, y in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(raw.ema["params"])):
        np.testing.assert_array_equal(x, y)  # load_trained hands out the averaged weights
    per = loop.evaluate_arrays(task, steps.make_eval_step(task), state, data["test"], 8)
    assert float(np.mean(per["loc_error_px"])) == pytest.approx(r["loc_error_px_mean"], rel=1e-5)
    per_raw = loop.evaluate_arrays(task, steps.make_eval_step(task), raw, data["test"], 8)
    assert float(np.mean(per_raw["loc_error_px"])) == pytest.approx(r["test_without_ema"]["loc_error_px_mean"],
                                                                    rel=1e-5)


@pytest.mark.slow
def test_init_from_starts_from_the_trained_weights(seg_data, tmp_path):
    cfg = seg_cfg(**{"train.epochs": 1, "train.ckpt_every_steps": 0})
    loop.train(cfg, seg_data, tmp_path / "a", progress=False)
    _, trained, _ = loop.load_trained(tmp_path / "a" / "checkpoints")
    # lr 0: fine-tuning keeps the weights it started from, so they must be the trained ones
    tuned = seg_cfg(**{"train.epochs": 1, "train.ckpt_every_steps": 0, "optim.lr": 0.0,
                       "train.init_from": str(tmp_path / "a" / "checkpoints")})
    loop.train(tuned, seg_data, tmp_path / "b", progress=False)
    _, state, _ = loop.load_trained(tmp_path / "b" / "checkpoints")
    fresh = steps.init_state(steps.make_task(cfg), 0)
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), trained.params, state.params)
    assert all(jax.tree_util.tree_leaves(same))
    moved = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), fresh.params, state.params)
    assert not all(jax.tree_util.tree_leaves(moved))
    other = seg_cfg(**{"model.base_width": 8, "train.init_from": str(tmp_path / "a" / "checkpoints")})
    with pytest.raises(steps.DataMismatchError, match="init_from=.*do not match"):
        loop.init_from_trained(steps.init_state(steps.make_task(other), 0), str(tmp_path / "a" / "checkpoints"))
