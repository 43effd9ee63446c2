"""Inference equals the training evaluation path on the same pixels, and refuses what it cannot use."""

import numpy as np
import pytest

from mreg import inference
from mreg.train import loop, steps
from mreg.train.commands import prepare_localiser_arrays


def _predict(task):
    """The training evaluation's network output: (B, c, c) femur probability or (B, 2) centre."""
    import jax

    return jax.jit(lambda state, batch: steps.eval_step(task, state, batch)[1])


@pytest.fixture(scope="module")
def frame():
    from mreg.config import load_config
    from mreg.sim.capture import capture_frame, make_bench, raycaster_for
    from mreg.sim.run import protocol_frames

    cfg = load_config("mreg/configs/simulate.py", ["seed=4242", "static.n_poses=1", "static.frames_per_pose=1"])
    bench = make_bench(cfg, 0)
    spec = protocol_frames(bench, cfg)[0]
    return capture_frame(bench, spec["T_world_cam"], spec["T_world_femur"], rng=np.random.default_rng(0),
                         raycaster=raycaster_for(bench, np.eye(4)))


@pytest.mark.slow
def test_segment_equals_the_training_evaluation(frame):
    net = inference.load_network("segmenter")
    seg = inference.Segment(net)
    m = (frame["label"] == 1) & frame["valid"]
    centre = np.argwhere(m).mean(0) + [7.3, -11.6]  # off the femur's centre, as a localiser would be
    prob, origin = seg(frame["xyz"], frame["valid"], frame["rgb"], centre)
    r0, c0 = origin
    assert (r0, c0) == tuple(np.clip(np.round(centre).astype(int) - 64, 0, [360 - 128, 640 - 128]))
    win = np.s_[r0:r0 + 128, c0:c0 + 128]
    task, state, _ = loop.load_trained("segmenter")
    batch = {k: frame[k][win][None] for k in ("xyz", "valid", "label", "rgb")}
    ref = np.asarray(_predict(task)(state, batch))[0] * frame["valid"][win]
    np.testing.assert_allclose(np.asarray(prob), ref, atol=2e-4)
    gt = m[win]
    iou = (np.asarray(prob) * gt).sum() / (np.asarray(prob).sum() + gt.sum() - (np.asarray(prob) * gt).sum())
    assert iou > 0.7


@pytest.mark.slow
def test_localise_equals_the_training_evaluation_in_full_resolution_pixels(frame):
    net = inference.load_network("localiser")
    centre = np.asarray(inference.Localise(net)(frame["rgb"]))
    task, state, cfg = loop.load_trained("localiser")
    arrays = prepare_localiser_arrays(frame["rgb"][None], np.zeros((1, 2)), tuple(cfg.data.crop_hw),
                                      int(cfg.data.downscale))
    c_net = np.asarray(_predict(task)(state, {"rgb": arrays["rgb"], "centre_rc": arrays["centre_rc"]}))[0]
    f = int(cfg.data.downscale)
    r0, c0 = (360 - cfg.data.crop_hw[0]) // 2, (640 - cfg.data.crop_hw[1]) // 2
    np.testing.assert_allclose(centre, c_net * f + (f - 1) / 2 + [r0, c0], atol=1e-2)
    true = np.argwhere((frame["label"] == 1) & frame["valid"]).mean(0)
    assert np.linalg.norm(centre - true) < 25.0


def test_crop_points_has_a_fixed_size_and_zero_weight_below_the_threshold():
    xyz = np.random.default_rng(0).normal(size=(40, 50, 3)).astype(np.float32)
    prob = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16)
    pts, w = inference.crop_points(xyz, prob, (3, 5), 16, stride=2, min_prob=0.5)
    assert pts.shape == (64, 3) and w.shape == (64,)
    np.testing.assert_array_equal(pts.reshape(8, 8, 3), xyz[3:19:2, 5:21:2])
    assert np.all((w == 0) == (prob[::2, ::2].reshape(-1) < 0.5))
    np.testing.assert_array_equal(w[w > 0], prob[::2, ::2].reshape(-1)[w > 0])


def test_uniform_weighting_keeps_the_points_and_mask_with_weight_one():
    import jax.numpy as jnp

    xyz = np.random.default_rng(1).normal(size=(40, 50, 3)).astype(np.float32)
    prob = np.random.default_rng(2).uniform(size=(16, 16)).astype(np.float32)
    pts_p, w_p = inference.crop_points(xyz, prob, (3, 5), 16, stride=2, min_prob=0.4)
    pts_u, w_u = inference.crop_points(xyz, prob, (3, 5), 16, stride=2, min_prob=0.4, weighting="uniform")
    np.testing.assert_array_equal(pts_u, pts_p)
    np.testing.assert_array_equal(w_u, (w_p > 0).astype(np.float32))
    _, w_jax = inference.crop_points(jnp.asarray(xyz), jnp.asarray(prob), (3, 5), 16, 2, 0.4, "uniform")
    np.testing.assert_array_equal(np.asarray(w_jax), w_u)
    with pytest.raises(ValueError, match="weighting must be one of"):
        inference.crop_points(xyz, prob, (3, 5), 16, weighting="binary")


def test_point_map_median_matches_the_in_graph_median():
    from mreg.models import normalise_point_map, point_map_median

    rng = np.random.default_rng(1)
    xyz = rng.normal(300, 40, (32, 32, 3)).astype(np.float32)
    valid = rng.random((32, 32)) > 0.3
    xyz[~valid] = 0
    a = np.asarray(normalise_point_map(xyz, valid))
    b = np.asarray(normalise_point_map(xyz, valid, median_mm=point_map_median(xyz, valid)))
    np.testing.assert_allclose(a, b, atol=1e-6)
    empty = np.zeros((32, 32), bool)
    np.testing.assert_array_equal(np.asarray(normalise_point_map(xyz, empty, median_mm=point_map_median(xyz, empty))), 0)


def test_missing_checkpoint_and_wrong_network_are_clear(tmp_path):
    with pytest.raises(inference.InferenceError, match="no trained network"):
        inference.load_network(tmp_path / "nothing")
    net = inference.load_network("localiser")
    with pytest.raises(inference.InferenceError, match="not a segmenter"):
        inference.Segment(net)
    with pytest.raises(inference.InferenceError, match="uint8 colour image"):
        inference.Localise(net)(np.zeros((360, 640), np.uint8))
