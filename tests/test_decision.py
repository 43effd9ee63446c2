"""Accept/reject of registrations: the expected noise, each test of decide(), refusals of bad poses and inputs."""

import json

import numpy as np
import jax.numpy as jnp
import pytest

from mreg.registration import bone_model
from mreg.registration import decision
from mreg.registration import icp
from mreg.registration import synthetic
from mreg.sim import d415
from mreg.sim.anatomy import load_bone


@pytest.fixture(scope="module")
def model(request):
    return bone_model.load_bone_model(load_bone("femur"), cache_dir=request.config.cache.mkdir("mreg_fields"))


@pytest.fixture(scope="module")
def view(model):
    rng = np.random.default_rng(3)
    T_fc = synthetic.setup_camera(model.frame, rng, distance_mm=(450.0, 450.0))
    pts, _ = synthetic.partial_view(model.mesh, T_fc, n_points=2500, noise_mm=d415.expected_depth_noise_mm, seed=3,
                            axis=model.frame.mechanical_axis)
    return pts.astype(np.float32), T_fc


def judge(model, pts, T, iterations=0):
    pp, wp = icp.pad_points(pts)
    return icp.icp(model.field, jnp.asarray(pp), jnp.asarray(wp), jnp.asarray(T, jnp.float32),
                 cfg=icp.ICPConfig(max_iterations=iterations))


def test_expected_depth_noise_is_intels_model_with_quantisation():
    cam = d415.d415()
    z = np.array([300.0, 500.0, 700.0])
    rms = z ** 2 * 0.08 / (cam.depth.fx * cam.baseline_mm)
    np.testing.assert_allclose(d415.expected_depth_noise_mm(z), np.sqrt(rms ** 2 + 1.0 / 12.0))
    np.testing.assert_allclose(d415.expected_depth_noise_mm(z, noise_cfg={"quantise": False}), rms)
    assert np.all(d415.expected_depth_noise_mm(z, noise_cfg={"enabled": False}) == 0)


def test_expected_residual_is_the_depth_noise_along_the_normal(model, view):
    from mreg.registration import field

    pts, T = view  # T_model_points = T_femur_cam
    r = decision.expected_residual_mm(model.field, pts, T, depth_noise_mm=1.0)
    d = pts / pts[:, 2:3]  # the rays with unit z
    assert np.all((r >= 0) & (r <= np.linalg.norm(d, axis=1) + 1e-6))
    x = pts @ T[:3, :3].T + T[:3, 3]
    _, n, _ = field.lookup_nearest(model.field, jnp.asarray(x, jnp.float32))
    n_cam = np.asarray(n, np.float64) @ T[:3, :3]
    np.testing.assert_allclose(r, np.abs(np.sum(d * n_cam, 1)), rtol=1e-5)
    r2 = decision.expected_residual_mm(model.field, pts, T)  # the D415's noise by default
    np.testing.assert_allclose(r2, r * d415.expected_depth_noise_mm(pts[:, 2]), rtol=1e-5)


@pytest.mark.slow
def test_true_pose_accepted_and_a_10_degree_perturbation_refused(model, view):
    pts, T_true = view
    noise = decision.expected_residual_mm(model.field, pts, T_true)
    good = decision.decide(judge(model, pts, T_true), noise)
    assert good.accept, good.reasons
    T_bad = synthetic.perturb(T_true, np.radians(10.0), 0.0, model.distal_centre, np.random.default_rng(0))
    bad = decision.decide(judge(model, pts, T_bad), decision.expected_residual_mm(model.field, pts, T_bad))
    assert not bad.accept and any("residual" in r for r in bad.reasons), bad
    json.dumps(bad.summary())


@pytest.mark.slow
def test_blob_and_plane_refused(model):
    rng = np.random.default_rng(0)
    blob = (np.array([0.0, 0.0, 500.0]) + rng.uniform(-1.0, 1.0, (40, 3))).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = model.distal_centre - blob.mean(0)
    d = decision.decide(judge(model, blob, T, iterations=30), 0.8)
    assert not d.accept and any("too few points" in r for r in d.reasons) and any("compact" in r for r in d.reasons)
    uv = rng.uniform(-15.0, 15.0, (800, 2))
    plane = np.concatenate([uv, np.full((800, 1), 500.0)], 1).astype(np.float32)
    T[:3, 3] = model.distal_centre - plane.mean(0)
    d = decision.decide(judge(model, plane, T, iterations=30), 0.8)
    assert not d.accept and any("flat" in r for r in d.reasons)


def test_prediction_gates(model, view):
    pts, T_true = view
    res = judge(model, pts, T_true)
    noise = decision.expected_residual_mm(model.field, pts, T_true)
    c = model.distal_centre
    assert decision.decide(res, noise, T_predicted=T_true, centre_model=c).accept
    rng = np.random.default_rng(1)
    near = synthetic.perturb(T_true, np.radians(3.0), 3.0, c, rng)
    d = decision.decide(res, noise, T_predicted=near, centre_model=c)
    assert d.accept and d.pred_mm == pytest.approx(3.0, abs=1e-3) and d.pred_deg == pytest.approx(3.0, abs=1e-3)
    for deg, mm in ((12.0, 0.0), (0.0, 15.0)):
        d = decision.decide(res, noise, T_predicted=synthetic.perturb(T_true, np.radians(deg), mm, c, rng), centre_model=c)
        assert not d.accept and any("prediction" in r for r in d.reasons)
    with pytest.raises(icp.RegistrationError, match="centre_model"):
        decision.decide(res, noise, T_predicted=T_true)


def test_ambiguity_needs_a_margin(model, view):
    pts, T_true = view
    res = judge(model, pts, T_true)
    noise = decision.expected_residual_mm(model.field, pts, T_true)
    assert decision.decide(res, noise, runner_up_cost_mm=2.0, cost_mm=0.7).accept
    d = decision.decide(res, noise, runner_up_cost_mm=0.75, cost_mm=0.7)
    assert not d.accept and any("ambiguous" in r for r in d.reasons)


def test_rotation_spread_from_the_covariance():
    C = np.zeros((6, 6))
    C[:3, :3] = np.eye(3) * 100.0  # translation variance does not count
    C[3:, 3:] = np.diag([1e-6, 4e-6, np.radians(2.0) ** 2])
    assert decision.rotation_std_deg(C) == pytest.approx(2.0)
    C[4, 4] = np.nan
    assert decision.rotation_std_deg(C) == np.inf
