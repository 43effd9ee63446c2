"""The 7-channel segmenter input: point map + validity + the registered colour crop."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from mreg import models
from mreg.data import dataset
from mreg.train import loop
from mreg.train import steps
from mreg.train import synthetic

from test_train_loop import seg_cfg


def test_unet_input_appends_normalised_colour():
    rng = np.random.default_rng(0)
    xyz = rng.normal([0, 0, 500], 20, (2, 16, 16, 3)).astype(np.float32)
    valid = rng.uniform(size=(2, 16, 16)) > 0.2
    rgb = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    x7 = np.asarray(models.unet_input(xyz, valid, 7, rgb))
    x4 = np.asarray(models.unet_input(xyz, valid, 4))
    assert x7.shape == (2, 16, 16, 7)
    np.testing.assert_array_equal(x7[..., :4], x4)
    np.testing.assert_allclose(x7[..., 4:], (rgb / 255.0 - 0.5) / 0.25, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="needs the colour crop"):
        models.unet_input(xyz, valid, 7)
    with pytest.raises(ValueError, match="does not match the point map"):
        models.unet_input(xyz, valid, 7, rgb[:, :8])
    with pytest.raises(ValueError, match="one of"):
        models.unet_input(xyz, valid, 5)


def test_rgb_crops_cut_the_point_maps_window():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (3, 50, 70, 3), dtype=np.uint8)
    origin = np.array([[0, 0], [10, 30], [30, 50]], np.int32)
    crops = dataset.rgb_crops(rgb, origin, 20)
    for i, (r, c) in enumerate(origin):
        np.testing.assert_array_equal(crops[i], rgb[i, r:r + 20, c:c + 20])
    with pytest.raises(dataset.DatasetError, match="outside"):
        dataset.rgb_crops(rgb, np.array([[0, 0], [0, 0], [31, 0]]), 20)


def test_seven_channel_task_needs_rgb_and_checks_its_shape():
    task = steps.make_task(seg_cfg(**{"model.in_channels": 7}))
    assert task.uses_rgb and task.input_keys == ("xyz", "valid", "label", "rgb")
    d = synthetic.segmenter_arrays(4, 40, 0)
    assert steps.check_arrays(task, d) == 4
    with pytest.raises(steps.DataMismatchError, match="no 'rgb'"):
        steps.check_arrays(task, {k: v for k, v in d.items() if k != "rgb"})
    with pytest.raises(steps.DataMismatchError, match=r"'rgb' has shape \(4, 40, 39, 3\)"):
        steps.check_arrays(task, dict(d, rgb=d["rgb"][:, :, :39]))
    assert steps.make_task(seg_cfg()).input_keys == ("xyz", "valid", "label")


@pytest.mark.slow
def test_colour_moves_with_the_pixels_under_augmentation():
    """With photometric jitter off, a colour crop that paints the label stays on the label after
    random crops, flips, rotations and scale (so the augmentation keeps colour and points aligned)."""
    cfg = seg_cfg(**{"model.in_channels": 7, "augment.photometric": False})
    task = steps.make_task(cfg)
    d = synthetic.segmenter_arrays(6, 40, 3)
    painted = np.repeat((d["label"] * 255)[..., None], 3, -1).astype(np.uint8)
    batch = {"xyz": d["xyz"], "valid": d["valid"], "label": d["label"], "rgb": painted}
    for seed in range(3):
        x, target = steps.prepare_inputs(task, batch, jax.random.PRNGKey(seed), train=True)
        colour = (np.asarray(x[..., 4]) * 0.25 + 0.5)
        np.testing.assert_allclose(colour, np.asarray(target), atol=1e-6)
    x, target = steps.prepare_inputs(task, batch, jax.random.PRNGKey(0), train=False)
    np.testing.assert_allclose(np.asarray(x[..., 4]) * 0.25 + 0.5, np.asarray(target), atol=1e-6)


@pytest.mark.slow
def test_photometric_jitter_changes_only_the_colour():
    task_on = steps.make_task(seg_cfg(**{"model.in_channels": 7}))
    task_off = steps.make_task(seg_cfg(**{"model.in_channels": 7, "augment.photometric": False}))
    d = synthetic.segmenter_arrays(4, 40, 5)
    key = jax.random.PRNGKey(2)
    x_on, t_on = steps.prepare_inputs(task_on, d, key, train=True)
    x_off, t_off = steps.prepare_inputs(task_off, d, key, train=True)
    np.testing.assert_array_equal(np.asarray(x_on[..., :4]), np.asarray(x_off[..., :4]))
    np.testing.assert_array_equal(np.asarray(t_on), np.asarray(t_off))
    assert np.abs(np.asarray(x_on[..., 4:]) - np.asarray(x_off[..., 4:])).mean() > 1e-3


@pytest.mark.slow
def test_seven_channel_segmenter_trains_and_evaluates(tmp_path):
    cfg = seg_cfg(**{"model.in_channels": 7, "train.epochs": 2})
    data = synthetic.split(synthetic.segmenter_arrays(16, 40, 4), (0.5, 0.25, 0.25))
    res = loop.train(cfg, data, tmp_path, progress=False)
    assert 0.0 <= res["weighted_iou"] <= 1.0 and np.isfinite(res["weighted_iou"])
    task, state, _ = loop.load_trained(tmp_path / "checkpoints", "best")
    assert task.uses_rgb
    with pytest.raises(steps.DataMismatchError, match="no 'rgb'"):
        steps.check_arrays(task, {k: v for k, v in data["test"].items() if k != "rgb"})


@pytest.mark.slow
def test_flip_average_prob_feeds_the_mirrored_crops_and_maps_back():
    from mreg.data import transforms

    rng = np.random.default_rng(6)
    xyz = rng.normal([5, -3, 480], 15, (16, 16, 3)).astype(np.float32)
    valid = rng.uniform(size=(16, 16)) > 0.2
    xyz[~valid] = 0
    rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    sample = {"xyz": jnp.asarray(xyz), "valid": jnp.asarray(valid), "rgb": jnp.asarray(rgb)}
    x = models.unet_input(xyz[None], valid[None], 7, rgb[None])
    seen = []

    def record(xi):
        seen.append(np.asarray(xi))
        return jax.nn.sigmoid(xi[..., 0] + xi[..., 4])

    models.flip_average_prob(record, x, "hv")
    mirrors = [transforms.hflip(sample), transforms.vflip(sample), transforms.vflip(transforms.hflip(sample))]
    for got, m in zip(seen[1:], mirrors):  # each pass sees the unet_input of a mirrored crop
        want = models.unet_input(m["xyz"][None], m["valid"][None], 7, m["rgb"][None])
        np.testing.assert_allclose(got, np.asarray(want), atol=1e-6)
    # a predictor that commutes with the mirrors gives its own output back; one that
    # reads the sign of x has it averaged out by the horizontal mirror
    even = lambda xi: jax.nn.sigmoid(jnp.abs(xi[..., 0]) + xi[..., 1] ** 2 + xi[..., 3])
    for tta in ("h", "hv"):
        np.testing.assert_allclose(models.flip_average_prob(even, x, tta), even(x), atol=1e-6)
    odd = lambda xi: jax.nn.sigmoid(3.0 * xi[..., 0])
    np.testing.assert_allclose(models.flip_average_prob(odd, x, "h"), 0.5, atol=1e-6)
    with pytest.raises(ValueError, match="tta must be one of"):
        models.flip_average_prob(even, x, "rot90")


@pytest.mark.slow
def test_eval_step_with_flips_matches_the_mean_of_mirrored_batches(tmp_path):
    cfg = seg_cfg(**{"model.in_channels": 7})
    task = steps.make_task(cfg)
    state = steps.init_state(task, 0)
    d = synthetic.segmenter_arrays(3, 40, 8)
    _, p0 = steps.eval_step(task, state, d)
    hb = {"xyz": d["xyz"][:, :, ::-1] * np.array([-1, 1, 1], np.int16), "valid": d["valid"][:, :, ::-1],
          "label": d["label"][:, :, ::-1], "rgb": d["rgb"][:, :, ::-1]}
    _, ph = steps.eval_step(task, state, hb)
    _, pm = steps.eval_step(task, state, d, "h")
    np.testing.assert_allclose(np.asarray(pm), (np.asarray(p0) + np.asarray(ph)[:, :, ::-1]) / 2, atol=1e-5)
