"""The shipped checkpoints load without training and work on a freshly simulated capture."""

import numpy as np
import pytest

from mreg.config import load_config
from mreg.data.make import capture_to_record
from mreg.models import ModelMismatchError
from mreg.sim import capture, motion
from mreg.sim.leg import leg_axes
from mreg.train import checkpoint, loop, steps
from mreg.train.commands import gt_arrays

@pytest.fixture(scope="module")
def fresh_capture():
    cfg = load_config("mreg/configs/dataset.py", ["seed=777", "tracker.probe_points=800"])
    b = capture.make_bench(cfg, 0, flexion_deg=45.0, exposure=0.8)
    axes = leg_axes(b.knee)
    poses = motion.static_protocol(2, 1, b.knee.femur_frame.distal_centre, rng=np.random.default_rng(777),
                                   distance_range_mm=(400.0, 550.0), up_world=axes.up, image_up_world=axes.thigh_up)
    rc = capture.raycaster_for(b, np.eye(4))
    records = []
    for i, p in enumerate(poses):
        f = capture.capture_frame(b, p["T_world_cam"], np.eye(4), rng=np.random.default_rng(i), raycaster=rc)
        rec, why = capture_to_record(f, b.probe_points_femurMarker, b.T_camMarker_cam_calibrated, cfg)
        assert rec is not None, why
        records.append(rec)
    return {k: np.stack([r[k] for r in records]) for k in records[0]}


@pytest.mark.slow
@pytest.mark.parametrize("network", ["segmenter", "localiser"])
def test_shipped_checkpoint_works_on_a_fresh_capture(network, fresh_capture):
    task, state, cfg = loop.load_trained(checkpoint.SHIPPED_MODELS_DIR / network, "best")
    arrays = gt_arrays(cfg, fresh_capture, np.arange(len(fresh_capture["session"])))
    per = loop.evaluate_arrays(task, steps.make_eval_step(task), state, arrays, 2)
    if network == "segmenter":
        assert np.mean(per["weighted_iou"]) > 0.5  # against the simulator's ground truth
    else:
        assert np.mean(per["loc_error_px"]) * float(cfg.data.downscale) < 25.0  # full-resolution pixels


def test_shipped_checkpoint_refuses_another_width():
    import jax

    cfg = checkpoint.read_config(checkpoint.SHIPPED_MODELS_DIR / "segmenter")
    cfg.model.base_width = int(cfg.model.base_width) * 2
    task = steps.make_task(cfg)
    template = jax.eval_shape(lambda: steps.init_state(task, 0))
    with pytest.raises(ModelMismatchError, match="base_width"):
        checkpoint.restore(checkpoint.SHIPPED_MODELS_DIR / "segmenter", template, "best", expected_signature=checkpoint.model_cfg_signature(cfg.model))


def _flat(d, prefix=""):
    return {f"{prefix}{k}": v for key, val in d.items()
            for k, v in (_flat(val, f"{key}.").items() if isinstance(val, dict) else [(key, val)])}


@pytest.mark.parametrize("name", ["segmenter", "localiser", "tidy/segmenter", "tidy/localiser"])
def test_shipped_configs_read_complete_with_their_saved_values(name):
    """read_config gives every key of the current default config; each saved value stays as saved."""
    import json

    from mreg.configs import CONFIGS_DIR

    saved = _flat(json.loads((checkpoint.SHIPPED_MODELS_DIR / name / "config.json").read_text()))
    cfg = _flat(checkpoint.read_config(checkpoint.SHIPPED_MODELS_DIR / name).to_dict())
    default = _flat(load_config(CONFIGS_DIR / f"train_{cfg['task']}.py").to_dict())
    assert set(default) <= set(cfg)
    for key, value in saved.items():
        assert (list(cfg[key]) if isinstance(cfg[key], tuple) else cfg[key]) == value, key
