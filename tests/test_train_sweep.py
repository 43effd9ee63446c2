"""Vmapped sweeps: every member equals its configuration trained alone; table and plot written."""

import csv

import numpy as np
import jax
import ml_collections as mlc
import pytest

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR
from mreg.train import steps
from mreg.train import sweep
from mreg.train import synthetic


def sweep_cfg():
    """experiments/configs/sweep.py at the size of a CPU test."""
    cfg = load_config(CONFIGS_DIR / "sweep.py")
    cfg.update_from_flattened_dict({
        "model.depth": 1, "model.dropout": 0.2, "loss.relu_pretrain_epochs": 0, "optim.lr": 1e-3,
        "optim.warmup_steps": 1, "optim.end_factor": 0.1, "optim.clip_norm": 0.0, "train.batch_size": 4,
        "train.eval_batch_size": 8, "train.epochs": 2, "data.stored_size": 24, "augment.crop_size": 16, "model.in_channels": 4,
        "sweep.lr": [1e-3, 1e-2], "sweep.seed": [0, 3], "sweep.bce_weight": [1.0, 0.2]})
    return cfg


def test_members_are_the_cartesian_product():
    ms = sweep.members_from_config(sweep_cfg())
    assert len(ms) == 8
    assert {(m["lr"], m["seed"], m["bce_weight"]) for m in ms} == \
        {(a, b, c) for a in (1e-3, 1e-2) for b in (0, 3) for c in (1.0, 0.2)}
    assert all(m["weight_decay"] == 1e-4 and m["dice_weight"] == 1.0 for m in ms)


@pytest.mark.slow
def test_each_member_equals_its_config_trained_alone():
    cfg = sweep_cfg()
    members = sweep.members_from_config(cfg)[::3]  # 3 members differing in lr, seed and loss weight
    d = synthetic.segmenter_arrays(8, 24, 1)
    batches = [{k: v[i * 4:(i + 1) * 4] for k, v in d.items()} for i in (0, 1, 0)]
    task = steps.make_task(cfg, 8)
    ts, es = sweep.make_sweep_steps(task)
    states = sweep.init_members(task, members)
    for b in batches:
        states, m = ts(states, b)
    ev = es(states, batches[0])
    for k, mem in enumerate(members):
        alone_cfg = sweep.member_config(cfg, mem)
        t1 = steps.make_task(alone_cfg, 8)
        s1 = steps.init_state(t1, int(alone_cfg.seed))
        step = steps.make_train_step(t1)
        for b in batches:
            s1, m1 = step(s1, b)
        got = sweep.member(states, k)
        for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(s1)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-6)
        np.testing.assert_allclose(m["loss"][k], m1["loss"], rtol=1e-5)
        e1 = steps.make_eval_step(t1)(s1, batches[0])
        np.testing.assert_allclose(ev["weighted_iou"][k], e1["weighted_iou"], rtol=1e-4, atol=1e-5)
    # the members really differ (not one configuration broadcast)
    p = jax.tree_util.tree_leaves(states.params)[0]
    assert not np.allclose(p[0], p[1]) and not np.allclose(p[1], p[2])


@pytest.mark.slow
def test_localiser_js_weight_members_equal_their_configs_alone():
    from test_train_loop import LOC_TEST, configured

    cfg = configured("train_localiser", dict(LOC_TEST, **{"loss.kind": "distance_js", "loss.js_weight": 1.0,
                                                           "loss.js_sigma_px": 16.0}))
    cfg.sweep = mlc.ConfigDict(dict(lr=[], weight_decay=[], seed=[], bce_weight=[], dice_weight=[],
                                    js_weight=[0.0, 2.0]))
    members = sweep.members_from_config(cfg)
    assert [m["js_weight"] for m in members] == [0.0, 2.0]
    d = synthetic.localiser_arrays(8, (48, 80), 0)
    task = steps.make_task(cfg, 8)
    ts, _ = sweep.make_sweep_steps(task)
    states = sweep.init_members(task, members)
    for _ in range(2):
        states, m = ts(states, d)
    for k, mem in enumerate(members):
        alone = sweep.member_config(cfg, mem)
        assert alone.loss.js_weight == mem["js_weight"]
        t1 = steps.make_task(alone, 8)
        s1, step = steps.init_state(t1, 0), steps.make_train_step(t1)
        for _ in range(2):
            s1, m1 = step(s1, d)
        np.testing.assert_allclose(m["loss"][k], m1["loss"], rtol=1e-5)
        got, want = dict(sweep.member(states, k).params), dict(s1.params)
        # the score conv's bias shifts every logit alike, so the softmax ignores it: its gradient is
        # rounding noise, which Adam scales up to steps of size lr in either direction
        got["score"], want["score"] = got["score"]["kernel"], want["score"]["kernel"]
        for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-6)
    assert float(m["loss"][1]) > float(m["loss"][0])  # the JS term is really weighted in
    cfg.loss.kind = "distance"
    with pytest.raises(steps.TrainConfigError, match="js_weight"):
        sweep.members_from_config(cfg)
    assert "js_weight" not in sweep.members_from_config(sweep_cfg())[0]


@pytest.mark.slow
def test_sweep_writes_table_and_plot(tmp_path):
    cfg = sweep_cfg()
    cfg.sweep.seed = [0]
    cfg.sweep.bce_weight = []
    data = synthetic.split(synthetic.segmenter_arrays(16, 24, 2), (0.5, 0.25, 0.25))
    r = sweep.sweep(cfg, data, tmp_path, progress=False)
    assert r["n_members"] == 2 and len(r["curves"]) == 2 and len(r["curves"][0]) == 2
    rows = list(csv.DictReader(open(tmp_path / "sweep.csv")))
    assert [float(x["lr"]) for x in rows] == [1e-3, 1e-2]
    assert all(0 <= float(x["test_weighted_iou"]) <= 1 for x in rows)
    best = r["members"][r["best_member"]]["best_val_weighted_iou"]
    assert best == max(x["best_val_weighted_iou"] for x in r["members"])
    assert best == max(max(c) for c in r["curves"])
    md = (tmp_path / "sweep.md").read_text().splitlines()
    assert md[0].startswith("| lr | weight_decay | seed") and len(md) == 4
    png = (tmp_path / "sweep_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
