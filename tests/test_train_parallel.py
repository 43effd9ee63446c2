"""Data-parallel training on 4 fake CPU devices equals single-device training; env parsing."""

import os
import subprocess
import sys
import textwrap

import pytest

from mreg.train import parallel

SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import numpy as np, jax
    from mreg.train import parallel, steps, synthetic
    assert jax.device_count() == 4, jax.devices()
    from mreg.config import load_config
    from mreg.configs import CONFIGS_DIR
    cfg = load_config(CONFIGS_DIR / "train_segmenter.py", ["model.base_width=4", "model.depth=1", "model.in_channels=4",
        "model.dropout=0.2", "loss.kind='paper_mse'", "loss.relu_pretrain_epochs=1", "optim.lr=3e-3",
        "optim.schedule='constant'", "optim.warmup_steps=0", "optim.clip_norm=0.0", "train.batch_size=8",
        "train.epochs=2", "data.stored_size=24", "augment.crop_size=16"])
    task = steps.make_task(cfg, 8)
    d = synthetic.segmenter_arrays(8, 24, 0)
    mesh = parallel.make_mesh()
    ts, es = parallel.make_sharded_steps(task, mesh)
    one = steps.make_train_step(task)
    s1 = steps.init_state(task, 0)
    s4 = parallel.replicate(steps.init_state(task, 0), mesh)
    for _ in range(3):
        b = parallel.shard_batch(d, mesh)
        assert len(b["xyz"].sharding.device_set) == 4
        assert b["xyz"].addressable_shards[0].data.shape == (2, 24, 24, 3)
        s4, m4 = ts(s4, b)
        s1, m1 = one(s1, d)
    assert len(jax.tree_util.tree_leaves(s4.params)[0].sharding.device_set) == 4  # replicated
    np.testing.assert_allclose(float(m4["loss"]), float(m1["loss"]), rtol=1e-5)
    for a, c in zip(jax.tree_util.tree_leaves(s4), jax.tree_util.tree_leaves(s1)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-4, atol=1e-6)
    e4 = es(s4, parallel.shard_batch(d, mesh)); e1 = steps.make_eval_step(task)(s1, d)
    np.testing.assert_allclose(np.asarray(e4["weighted_iou"]), np.asarray(e1["weighted_iou"]), rtol=1e-4, atol=1e-6)
    try:
        parallel.shard_batch({k: v[:6] for k, v in d.items()}, mesh)
        raise SystemExit("no error for 6 rows on 4 devices")
    except steps.DataMismatchError as e:
        assert "not divisible by 4 devices" in str(e)
    print("SHARDED_OK")
""")


@pytest.mark.slow
def test_sharded_step_equals_single_device_on_4_fake_cpus():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    for v in parallel.ENV_VARS:
        env.pop(v, None)
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0 and "SHARDED_OK" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]


def test_distributed_settings_from_environment():
    assert parallel.distributed_settings({}) is None
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert parallel.distributed_settings(env) == {"coordinator_address": "10.0.0.1:1234", "num_processes": 2,
                                             "process_id": 1}
    with pytest.raises(parallel.DistributedConfigError, match="missing JAX_PROCESS_ID"):
        parallel.distributed_settings({k: v for k, v in env.items() if k != "JAX_PROCESS_ID"})
    with pytest.raises(parallel.DistributedConfigError, match=r"must be in \[0, 2\)"):
        parallel.distributed_settings(dict(env, JAX_PROCESS_ID="2"))
