"""Prior terms of the ICP (mreg.registration.priors) and the labeller's correspondence rules: the
occlusion-aware kernel, the normal gate and the k-d tree nearest vertex."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mreg.geometry import se3_np
from mreg.registration import correspondences
from mreg.registration import icp
from mreg.registration.kernels import KernelError, check_kernel, kernel_weight
from mreg.registration.priors import HipPrior, PosePrior, pose_prior, prior_normal_equations


def _surface(n=45, spacing_mm=1.0):
    """A curved, wavy patch (no symmetry left for ICP to slide along): vertices (M, 3) and unit normals."""
    g = (np.arange(n) - n / 2) * spacing_mm
    x, y = np.meshgrid(g, g)
    z = 0.01 * x ** 2 + 0.02 * y ** 2 + 1.5 * np.sin(x / 6.0) * np.cos(y / 7.0)
    dzdx = 0.02 * x + 0.25 * np.cos(x / 6.0) * np.cos(y / 7.0)
    dzdy = 0.04 * y - 1.5 / 7.0 * np.sin(x / 6.0) * np.sin(y / 7.0)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    nrm = np.stack([-dzdx, -dzdy, np.ones_like(z)], -1).reshape(-1, 3)
    return v, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _model():
    v, n = _surface()
    return correspondences.VertexModel(jnp.asarray(v, jnp.float32), jnp.asarray(n, jnp.float32)), v, n


def _offset():
    return se3_np.exp(np.array([0.8, -0.5, 0.6, np.radians(1.0), np.radians(-0.8), np.radians(0.6)]))


def _points(v, T_model_points, step=7):
    """Every step-th vertex, mapped into a points' frame so that T_model_points is the true pose."""
    p = v[::step]
    return se3_np.transform_points(se3_np.inverse(T_model_points), p)


CFG = icp.ICPConfig(max_iterations=40, correspondence="vertex_nn", step_tol_mm=1e-5, step_tol_rad=1e-7)


def _cost(prior, A, centroid):
    """The prior's cost 1/2 e^T L e at the centred pose A (float64 NumPy reference)."""
    if isinstance(prior, PosePrior):
        T = A @ se3_np.translation(-centroid)
        e = se3_np.log(np.linalg.inv(np.asarray(prior.T_ref, np.float64)) @ T)
    else:
        h = se3_np.transform_points(np.linalg.inv(A), np.asarray(prior.head_model, np.float64)[None])[0]
        e = np.asarray(prior.centre_points, np.float64) - centroid - h
    return 0.5 * e @ np.asarray(prior.info, np.float64) @ e


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["pose", "hip"])
def test_prior_normal_equations_match_a_numpy_reference(kind):
    """g is the gradient of 1/2 e^T L e for a right perturbation A exp(delta); H is J^T L J (the cost's Hessian
    at e = 0), both by central differences in float64."""
    rng = np.random.default_rng(0)
    A = se3_np.exp(np.r_[rng.normal(0, 20, 3) + [0, 0, 500], rng.normal(0, 0.3, 3)])
    centroid = np.array([10.0, -20.0, 480.0])
    if kind == "pose":
        L = np.diag([0.5, 1.0, 2.0, 3e3, 4e3, 5e3])
        T_ref = A @ se3_np.translation(-centroid) @ se3_np.exp(np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.02, 3)])
        prior = PosePrior(T_ref, L)
    else:
        M = rng.normal(size=(3, 3))
        prior = HipPrior(centroid + [3.0, -40.0, 300.0], np.array([5.0, 2.0, 420.0]), M @ M.T + np.eye(3))
    with jax.enable_x64(True):
        prior = type(prior)(*(jnp.asarray(a, jnp.float64) for a in prior))
        H, g, cost = (np.asarray(a, np.float64)
                      for a in prior_normal_equations(prior, jnp.asarray(A, jnp.float64), jnp.asarray(centroid, jnp.float64)))
    f = lambda d: _cost(prior, A @ se3_np.exp(d), centroid)  # noqa: E731
    eps = 1e-5
    basis = np.eye(6) * eps
    g_num = np.array([(f(b) - f(-b)) / (2 * eps) for b in basis])
    np.testing.assert_allclose(cost, 2.0 * f(np.zeros(6)), rtol=1e-5)
    np.testing.assert_allclose(g, g_num, rtol=1e-4, atol=1e-6 * np.abs(g_num).max())
    # J^T L J against J by differences of the residual map's cost Hessian at its minimum: the Hessian of
    # 1/2 |L^1/2 (e(d) - e(0))|^2 at d = 0 is J^T L J
    if kind == "pose":
        e0 = se3_np.log(np.linalg.inv(np.asarray(T_ref)) @ A @ se3_np.translation(-centroid))
        err = lambda d: se3_np.log(np.linalg.inv(np.asarray(T_ref)) @ A @ se3_np.exp(d) @ se3_np.translation(-centroid))  # noqa: E731
    else:
        e0 = None
        err = lambda d: (np.asarray(prior.centre_points) - centroid  # noqa: E731
                         - se3_np.transform_points(np.linalg.inv(A @ se3_np.exp(d)), np.asarray(prior.head_model)[None])[0])
    J = np.stack([(err(b) - err(-b)) / (2 * eps) for b in basis], 1)
    np.testing.assert_allclose(H, J.T @ np.asarray(prior.info) @ J, rtol=1e-4, atol=1e-6 * np.abs(H).max())
    assert e0 is None or np.all(np.isfinite(e0))


@pytest.mark.slow
def test_a_tuple_of_priors_adds_their_terms():
    A = jnp.asarray(se3_np.exp(np.array([1.0, 2.0, 500.0, 0.1, -0.2, 0.05])), jnp.float32)
    c = jnp.asarray([0.0, 0.0, 490.0], jnp.float32)
    p1 = pose_prior(np.eye(4), 1.0, 0.5, residual_sigma_mm=4.0)
    p2 = HipPrior(jnp.asarray([0.0, 50.0, 900.0]), jnp.asarray([0.0, 0.0, 400.0]), jnp.eye(3))
    both = prior_normal_equations((p1, p2), A, c)
    for a, b1, b2 in zip(both, prior_normal_equations(p1, A, c), prior_normal_equations(p2, A, c)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b1) + np.asarray(b2), rtol=1e-6)
    zero = prior_normal_equations(None, A, c)
    assert all(not np.any(np.asarray(z)) for z in zero)


def test_pose_prior_information_is_the_residual_scale_over_the_prior_scale():
    p = pose_prior(np.eye(4), 2.0, 0.5, residual_sigma_mm=4.0)
    np.testing.assert_allclose(np.diag(np.asarray(p.info)), [4.0] * 3 + [(4.0 / np.radians(0.5)) ** 2] * 3, rtol=1e-6)


@pytest.mark.slow
def test_strong_pose_prior_holds_the_reference_and_a_zero_one_is_plain_icp():
    model, v, _ = _model()
    T_true = _offset()
    pts = jnp.asarray(_points(v, T_true), jnp.float32)
    plain = icp.icp(model, pts, None, None, cfg=CFG)
    assert np.abs(np.asarray(plain.pose) - T_true).max() < 0.02  # ICP alone finds the offset
    T_ref = se3_np.exp(np.array([0.3, 0.2, -0.1, 0.002, 0.001, -0.003]))
    held = icp.icp(model, pts, None, None, prior=pose_prior(T_ref, 1e-4, 1e-5), cfg=CFG)
    np.testing.assert_allclose(np.asarray(held.pose), T_ref, atol=1e-3)
    free = icp.icp(model, pts, None, None, prior=PosePrior(jnp.asarray(T_ref, jnp.float32), jnp.zeros((6, 6))), cfg=CFG)
    np.testing.assert_allclose(np.asarray(free.pose), np.asarray(plain.pose), atol=1e-5)
    assert int(free.iterations) == int(plain.iterations)
    # a moderate prior lands between the data's pose and the reference
    mid = icp.icp(model, pts, None, None, prior=pose_prior(T_ref, 0.05, 0.05), cfg=CFG)
    d_true = np.linalg.norm(np.asarray(mid.pose)[:3, 3] - T_true[:3, 3])
    d_ref = np.linalg.norm(np.asarray(mid.pose)[:3, 3] - T_ref[:3, 3])
    assert d_true > 0.05 and d_ref > 0.05


@pytest.mark.slow
def test_hip_prior_enters_as_a_prior_term():
    """A HipPrior passed as ``prior`` and inside a tuple give the same pose."""
    model, v, _ = _model()
    pts = jnp.asarray(_points(v, _offset()), jnp.float32)
    hip = HipPrior(jnp.asarray([5.0, 60.0, -300.0], jnp.float32), jnp.asarray([4.0, 62.0, -300.0], jnp.float32),
                   jnp.eye(3, dtype=jnp.float32) * 10.0)
    one = icp.icp(model, pts, None, None, prior=hip, cfg=CFG)
    both = icp.icp(model, pts, None, None, prior=(hip, PosePrior(jnp.eye(4), jnp.zeros((6, 6)))), cfg=CFG)
    np.testing.assert_allclose(np.asarray(both.pose), np.asarray(one.pose), atol=1e-5)
    assert np.abs(np.asarray(one.pose) - _offset()).max() > 0.05  # the hip term pulled it


def _tukey(r, c):
    return np.where(np.abs(r) < c, (1.0 - (r / c) ** 2) ** 2, 0.0)


def test_occlusion_aware_kernel_is_narrow_behind_the_surface():
    """The labeller's kernel: Tukey as wide as the gate in front of the surface, behind_mm behind it."""
    r = np.linspace(-6.0, 6.0, 241)
    for gate, behind in ((5.0, 1.5), (1.5, 1.5), (1.0, 1.5)):
        w = np.asarray(kernel_weight(jnp.asarray(r), "tukey", gate, min(gate, behind)))
        np.testing.assert_allclose(w, _tukey(r, np.where(r < 0, min(gate, behind), gate)), atol=1e-6)
    w = np.asarray(kernel_weight(jnp.asarray(r), "tukey", 5.0))
    np.testing.assert_allclose(w, _tukey(r, 5.0), atol=1e-6)  # symmetric without scale_behind
    np.testing.assert_allclose(np.asarray(kernel_weight(jnp.asarray(r), "huber", 2.0, 1.0)),
                               np.where(r < 0, np.minimum(1.0, 1.0 / np.maximum(np.abs(r), 1e-30)),
                                        np.minimum(1.0, 2.0 / np.maximum(np.abs(r), 1e-30))), atol=1e-6)
    with pytest.raises(KernelError, match="behind"):
        check_kernel("tukey", 1.0, 0.0)


def test_normal_compatible_accepts_either_sign_and_rejects_other_orientations():
    n = np.array([[0.0, 0.0, 1.0]] * 4)
    m = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [np.sin(0.5), 0.0, np.cos(0.5)], [1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(correspondences.normal_compatible(jnp.asarray(m), jnp.asarray(n), 0.9)),
                                  [True, True, False, False])
    np.testing.assert_array_equal(np.asarray(correspondences.normal_compatible(jnp.asarray(m.T), jnp.asarray(n.T), 0.0, axis=0)),
                                  [True] * 4)


@pytest.mark.slow
def test_normal_gate_and_behind_kernel_drop_the_pairs_the_labeller_rejects():
    """At the true pose: points whose own normals are turned 60 degrees are not inliers; points 2 mm behind the
    surface get no weight with a 1.5 mm kernel behind it, while points 2 mm in front keep theirs."""
    model, v, n = _model()
    idx = np.arange(0, len(v), 5)
    p, nrm = v[idx].copy(), n[idx].copy()
    turned = np.zeros(len(idx), bool)
    turned[::4] = True
    rot = se3_np.exp(np.array([0, 0, 0, np.radians(60.0), 0, 0]))[:3, :3]
    nrm[turned] = nrm[turned] @ rot.T
    cfg = CFG._replace(max_iterations=0, min_normal_cos=0.9)
    r = icp.icp(model, jnp.asarray(p, jnp.float32), None, None, cfg=cfg, normals=jnp.asarray(nrm, jnp.float32))
    assert int(r.n_inliers) == int((~turned).sum())
    no_gate = icp.icp(model, jnp.asarray(p, jnp.float32), None, None, cfg=CFG._replace(max_iterations=0))
    assert int(no_gate.n_inliers) == len(idx)
    with pytest.raises(icp.RegistrationError, match="normals"):
        icp.icp(model, jnp.asarray(p, jnp.float32), None, None, cfg=cfg)
    # residual sign: points moved 2 mm along (behind) / against (in front of) the normal, which faces +z
    from mreg.registration.icp import _evaluate, _prepare

    for sign, weighted in ((-1.0, False), (1.0, True)):
        q = v[idx] + sign * 2.0 * n[idx]
        pp = _prepare(jnp.asarray(q, jnp.float32), None, None)
        A = jnp.asarray(se3_np.translation(np.asarray(pp.centroid)), jnp.float32)
        c = CFG._replace(kernel="tukey", kernel_scale_mm=5.0, kernel_scale_behind_mm=1.5)
        _, w, gate, _ = _evaluate(correspondences.vertex_nn, model, A, pp.pc, pp.w0, pp.valid, c)
        inner = np.asarray(gate) & (np.abs(v[idx, 0]) < 15) & (np.abs(v[idx, 1]) < 15)  # away from the patch's rim
        assert inner.sum() > 50
        assert np.all(np.asarray(w)[inner] > 0.5) == weighted and np.all(np.asarray(w)[inner] == 0.0) != weighted


def test_kdtree_correspondence_is_the_brute_force_nearest_vertex_and_skips_padding():
    rng = np.random.default_rng(0)
    v = rng.uniform(-20, 20, (700, 3)).astype(np.float32)
    nrm = rng.normal(size=(700, 3)).astype(np.float32)
    padded = correspondences.VertexModel(jnp.asarray(np.concatenate([v, np.full((324, 3), np.inf, np.float32)])),
                           jnp.asarray(np.concatenate([nrm, np.zeros((324, 3), np.float32)])))
    x = jnp.asarray(rng.uniform(-25, 25, (300, 3)), jnp.float32)
    q, n, ok = correspondences.vertex_kdtree(padded, x)
    q_ref, n_ref, ok_ref = correspondences.vertex_nn(correspondences.VertexModel(jnp.asarray(v), jnp.asarray(nrm)), x)
    np.testing.assert_array_equal(np.asarray(q), np.asarray(q_ref))
    np.testing.assert_array_equal(np.asarray(n), np.asarray(n_ref))
    assert np.all(np.asarray(ok)) and np.all(np.asarray(ok_ref))
    assert "vertex_kdtree" in correspondences.CORRESPONDENCES
