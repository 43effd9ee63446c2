"""ICP solver tests: Open3D oracle, exact recovery, vmap/jit equivalence, robust kernels, bad input, gradients, point-to-point."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from mreg.registration import correspondences
from mreg.registration import diff
from mreg.registration.field import cached_field
from mreg.registration import icp
from mreg.registration import synthetic
from mreg.io.mesh import to_open3d
from mreg.sim.anatomy import load_bone


@pytest.fixture(scope="module")
def mesh():
    return load_bone("femur")


@pytest.fixture(scope="module")
def field(mesh, request):
    cache = request.config.cache.mkdir("mreg_fields")  # persists between runs, inside .pytest_cache
    return cached_field(mesh, voxel_mm=1.0, cache_dir=cache)[0]


@pytest.fixture(scope="module")
def view(mesh):
    pts, T_cam_femur = synthetic.partial_view(mesh, n_points=1500, noise_mm=0.0, seed=1)
    return pts, np.linalg.inv(T_cam_femur), synthetic.distal_centre(mesh.vertices)


def vertex_model(mesh, dtype=jnp.float32):
    vn = np.asarray(to_open3d(mesh).vertex_normals)
    return correspondences.VertexModel(jnp.asarray(mesh.vertices, dtype), jnp.asarray(vn, dtype)), vn


@pytest.mark.parametrize("metric, correspondence", [pytest.param("point_to_plane", "vertex_nn", marks=pytest.mark.slow),
                                                    ("point_to_point", "vertex_kdtree")])
def test_matches_open3d_with_exact_nn(mesh, metric, correspondence):
    import open3d as o3d

    pts, T_cf = synthetic.partial_view(mesh, n_points=800, noise_mm=0.3, seed=3)
    T_true = np.linalg.inv(T_cf)
    c = synthetic.distal_centre(mesh.vertices)
    model, vn = vertex_model(mesh)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices))
    tgt.normals = o3d.utility.Vector3dVector(vn)
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=30)
    cfg = icp.ICPConfig(correspondence=correspondence, max_iterations=30, step_tol_mm=0.0, step_tol_rad=0.0,
                      damping=0.0, max_distance_mm=10.0, metric=metric)
    estimation = {"point_to_plane": reg.TransformationEstimationPointToPlane,
                  "point_to_point": reg.TransformationEstimationPointToPoint}[metric]()
    for seed in range(2):
        T0 = synthetic.perturb(T_true, np.radians(6), 6, c, np.random.default_rng(seed))
        ref = reg.registration_icp(src, tgt, 10.0, T0, estimation, crit)
        r = icp.icp(model, jnp.asarray(pts, jnp.float32), None, jnp.asarray(T0, jnp.float32), cfg=cfg)
        dmm, ddeg = synthetic.pose_error(np.asarray(r.pose), ref.transformation, c)
        assert dmm < 0.01 and ddeg < 0.01, (dmm, ddeg)
        assert abs(float(r.fitness) - ref.fitness) < 1e-9
        # and it moved a long way from the start: the comparison is not trivial
        assert synthetic.pose_error(T0, ref.transformation, c)[1] > 3.0


@pytest.mark.slow
def test_recovers_known_pose_from_noiseless_view_with_field(field, view, mesh):
    pts, T_true, c = view
    cfg = icp.ICPConfig(max_iterations=60)
    rng = np.random.default_rng(0)
    P = jnp.asarray(pts, jnp.float32)
    for _ in range(4):
        T0 = synthetic.perturb(T_true, np.radians(15), 15.0, c, rng)
        r = icp.icp(field, P, None, jnp.asarray(T0, jnp.float32), cfg=cfg)
        dmm, ddeg = synthetic.pose_error(np.asarray(r.pose), T_true, c)
        assert dmm < 0.01 and ddeg < 0.01, (dmm, ddeg)
        assert bool(r.converged) and int(r.status) == icp.OK and float(r.fitness) == 1.0
        assert float(r.rmse_mm) < 0.05
    # a final refinement with exact closest points on the triangles (host callback) removes the
    # remaining nearest-voxel error almost entirely (exact correspondences have no limit cycles, so the
    # tolerances can be far below the defaults, which are set for the nearest-voxel field)
    corr = correspondences.mesh_exact_correspond(mesh.vertices, mesh.triangles)
    ref = icp.icp(None, P, None, r.pose, cfg=icp.ICPConfig(max_iterations=5, step_tol_mm=1e-4, step_tol_rad=1e-6),
                correspond=corr)
    dmm, ddeg = synthetic.pose_error(np.asarray(ref.pose), T_true, c)
    assert dmm < 1e-3 and ddeg < 1e-3, (dmm, ddeg)


@pytest.mark.slow
def test_vmap_over_initial_poses_and_frames_equals_loop_and_jit_equals_eager(field, view):
    pts, T_true, c = view
    rng = np.random.default_rng(1)
    cfg = icp.ICPConfig(max_iterations=20)
    T0 = jnp.asarray(np.stack([synthetic.perturb(T_true, np.radians(5), 5, c, rng) for _ in range(3)]), jnp.float32)
    P = jnp.asarray(pts[:600], jnp.float32)
    batch = icp.icp_batch(field, P, None, T0, cfg=cfg)
    for k in range(3):
        single = icp.icp(field, P, None, T0[k], cfg=cfg)
        np.testing.assert_allclose(batch.pose[k], single.pose, atol=2e-4)
        assert int(batch.iterations[k]) == int(single.iterations)
    # over frames (different point sets, each with its own weights)
    frames = jnp.stack([P, P[::-1] + 0.0])
    wts = jnp.stack([jnp.ones(600), jnp.linspace(0.5, 1.0, 600)]).astype(jnp.float32)
    fb = icp.icp_batch(field, frames, wts, T0[0], cfg=cfg)
    for k in range(2):
        single = icp.icp(field, frames[k], wts[k], T0[0], cfg=cfg)
        np.testing.assert_allclose(fb.pose[k], single.pose, atol=2e-4)
    # eager (no jit) gives the same answer
    with jax.disable_jit():
        eager = icp._icp(correspondences.field_nearest, field, P, None, T0[0], None, cfg._replace(max_iterations=5))
    jitted = icp.icp(field, P, None, T0[0], cfg=cfg._replace(max_iterations=5))
    np.testing.assert_allclose(eager.pose, jitted.pose, atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["huber", "tukey", "geman_mcclure"])
def test_robust_kernels_resist_20_percent_outliers(field, view, kernel):
    pts, T_true, c = view
    rng = np.random.default_rng(2)
    P = pts[:1000].copy()
    n_out = 200
    # outliers: points pushed 3-8 mm off the surface along the viewing ray (tissue, instruments)
    idx = rng.choice(len(P), n_out, replace=False)
    P[idx] *= (1.0 - rng.uniform(3.0, 8.0, n_out) / np.linalg.norm(P[idx], axis=1))[:, None]
    T0 = jnp.asarray(synthetic.perturb(T_true, np.radians(3), 3, c, rng), jnp.float32)
    base = icp.ICPConfig(max_iterations=60, max_distance_mm=10.0)
    l2 = icp.icp(field, jnp.asarray(P, jnp.float32), None, T0, cfg=base)
    rob = icp.icp(field, jnp.asarray(P, jnp.float32), None, T0, cfg=base._replace(kernel=kernel, kernel_scale_mm=1.0))
    e_l2 = synthetic.pose_error(np.asarray(l2.pose), T_true, c)
    e_rob = synthetic.pose_error(np.asarray(rob.pose), T_true, c)
    assert e_l2[0] > 1.0  # the outliers do hurt plain L2
    if kernel == "huber":  # bounded influence, not redescending: a partial cure
        assert e_rob[0] < 0.5 * e_l2[0] and e_rob[1] < e_l2[1], (e_l2, e_rob)
    else:  # redescending kernels all but ignore points 3-8 mm off
        assert e_rob[0] < 0.25 * e_l2[0] and e_rob[0] < 0.3 and e_rob[1] < 0.3, (e_l2, e_rob)


@pytest.mark.slow
def test_trimmed_gate_keeps_the_requested_fraction(field, view):
    pts, T_true, c = view
    r = icp.icp(field, jnp.asarray(pts[:500], jnp.float32), None, jnp.asarray(T_true, jnp.float32),
              cfg=icp.ICPConfig(trim_keep=0.8, max_iterations=3))
    assert abs(int(r.n_inliers) - 400) <= 1


@pytest.mark.slow
def test_bad_inputs_are_flagged(field, view):
    pts, T_true, c = view
    T = jnp.asarray(T_true, jnp.float32)
    P = jnp.asarray(pts[:400], jnp.float32)
    w = jnp.zeros(400).at[:4].set(1.0)
    r = icp.icp(field, P, w, T)
    assert int(r.status) & icp.TOO_FEW_POINTS
    with pytest.raises(icp.RegistrationError, match="fewer than 6"):
        icp.check_result(r)
    r = icp.icp(field, P.at[5].set(jnp.nan), None, T)
    assert int(r.status) & icp.NAN_INPUT and int(r.n_valid) == 399
    # a planar patch of points (a flat plane through the distal femur's surface points)
    g = np.stack(np.meshgrid(np.linspace(-15, 15, 20), np.linspace(-15, 15, 20)), -1).reshape(-1, 2)
    plane = pts[:400].mean(0) + np.concatenate([g, np.zeros((400, 1))], 1)
    r = icp.icp(field, jnp.asarray(plane, jnp.float32), None, T)
    assert int(r.status) & icp.DEGENERATE
    # far outside the field: the pose is 500 mm off
    Tfar = T.at[0, 3].add(500.0)
    r = icp.icp(field, P, None, Tfar)
    assert int(r.status) & icp.OUTSIDE_FIELD and int(r.n_outside) == 400
    with pytest.raises(icp.RegistrationError, match="outside the closest-point field"):
        icp.check_result(r)
    assert "outside" in " ".join(icp.status_messages(r.status))
    # a good input has none of these
    ok = icp.icp(field, P, None, T)
    assert int(ok.status) == icp.OK and icp.summary(ok)["ok"]


@pytest.mark.slow
def test_covariance_is_the_scaled_inverse_hessian(field, mesh):
    pts, T_cf = synthetic.partial_view(mesh, n_points=800, noise_mm=0.5, seed=4)
    r = icp.icp(field, jnp.asarray(pts, jnp.float32), None, jnp.asarray(np.linalg.inv(T_cf), jnp.float32))
    H, cov = np.asarray(r.hessian, np.float64), np.asarray(r.covariance, np.float64)
    np.testing.assert_allclose(H, H.T, rtol=1e-4, atol=1e-3)
    assert np.all(np.linalg.eigvalsh(H) > 0)
    s2 = float(r.rmse_mm) ** 2 * int(r.n_inliers) / (int(r.n_inliers) - 6)
    np.testing.assert_allclose(cov @ H, s2 * np.eye(6), atol=2e-2 * s2)
    assert 0.3 < float(r.rmse_mm) < 0.7  # ~ the 0.5 mm depth noise


@pytest.mark.slow
def test_gradients_match_finite_differences(mesh):
    with jax.enable_x64(True):
        pts, T_cf = synthetic.partial_view(mesh, n_points=300, noise_mm=1.0, seed=7)
        T_true = np.linalg.inv(T_cf)
        vn = np.asarray(to_open3d(mesh).vertex_normals)
        model = correspondences.VertexModel(jnp.asarray(mesh.vertices), jnp.asarray(vn))
        cfg = icp.ICPConfig(correspondence="vertex_nn", max_iterations=60, step_tol_mm=1e-9, step_tol_rad=1e-11,
                          damping=0.0)
        P = jnp.asarray(pts)
        w = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.0, len(pts)))
        T0 = jnp.asarray(T_true)
        # the implicit gradient is that of a fixed point: check the solver reached one (with exact NN to
        # vertices, noisy views can also end in a 2-cycle of correspondence sets, where it does not apply)
        assert bool(icp.icp(model, P, w, T0, cfg=cfg).converged)
        M = jnp.asarray(np.random.default_rng(1).standard_normal((3, 4)))
        loss = lambda pose: jnp.sum(pose[:3, :] * M)
        gp, gw = jax.grad(lambda p, ww: loss(diff.implicit_pose(model, p, ww, T0, cfg)), (0, 1))(P, w)
        rng = np.random.default_rng(2)
        Vp = jnp.asarray(rng.standard_normal(P.shape))
        Vw = jnp.asarray(rng.standard_normal(w.shape))
        f = lambda p, ww: float(loss(icp.icp(model, p, ww, T0, cfg=cfg).pose))
        eps = 1e-5
        fd_p = (f(P + eps * Vp, w) - f(P - eps * Vp, w)) / (2 * eps)
        fd_w = (f(P, w + eps * Vw) - f(P, w - eps * Vw)) / (2 * eps)
        assert abs(float(jnp.sum(gp * Vp)) - fd_p) < 1e-5 * max(1.0, abs(fd_p)), (float(jnp.sum(gp * Vp)), fd_p)
        assert abs(float(jnp.sum(gw * Vw)) - fd_w) < 1e-5 * max(1.0, abs(fd_w)), (float(jnp.sum(gw * Vw)), fd_w)
        # unrolled fixed steps agree with the implicit gradient once converged
        gu = jax.grad(lambda p: loss(diff.unrolled_pose(model, p, w, T0, cfg._replace(max_iterations=12))))(P)
        np.testing.assert_allclose(gu, gp, rtol=1e-3, atol=1e-6 * float(jnp.max(jnp.abs(gp))) + 1e-9)


def test_closed_form_smallest_eigenvalue_matches_numpy():
    rng = np.random.default_rng(5)
    for scale in ([30.0, 20.0, 10.0], [40.0, 25.0, 1e-3], [5.0, 5.0, 5.0]):  # generic, nearly planar, isotropic
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        A = Q @ np.diag(np.square(scale)) @ Q.T
        got = float(icp._min_eig_sym3(jnp.asarray(A, jnp.float32)))
        assert abs(got - np.linalg.eigvalsh(A)[0]) <= 1e-6 * np.trace(A) + 1e-6


@pytest.mark.slow
def test_statistics_belong_to_the_returned_pose(field, view):
    pts, T_true, c = view
    P = jnp.asarray(pts, jnp.float32)
    T0 = jnp.asarray(synthetic.perturb(T_true, np.radians(3.0), 3.0, c, np.random.default_rng(11)), jnp.float32)
    r = icp.icp(field, P, None, T0, cfg=icp.ICPConfig(max_iterations=4, step_tol_mm=0.0, step_tol_rad=0.0))
    # a zero-iteration run at the returned pose evaluates there and nowhere else
    z = icp.icp(field, P, None, r.pose, cfg=icp.ICPConfig(max_iterations=0))
    assert int(r.iterations) == 4 and int(z.iterations) == 0
    assert int(r.n_inliers) == int(z.n_inliers)
    np.testing.assert_allclose(float(r.rmse_mm), float(z.rmse_mm), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(r.hessian), np.asarray(z.hessian), rtol=1e-3, atol=1e-3 * float(np.abs(z.hessian).max()))


# ---------------------------------------------------------------- point-to-point

def _indexed(model, x):
    """Known correspondences: point i's match is model[0][i] with normal model[1][i]."""
    q, n = model
    return q.astype(x.dtype), n.astype(x.dtype), jnp.all(jnp.isfinite(x), -1)


def _indexed_pairs(dtype, n=300, seed=0):
    """Points (N, 3) in a 60 mm box, a known T_model_points and the exact matches (model targets, unit normals)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-30.0, 30.0, (n, 3)) + np.array([10.0, -20.0, 400.0])
    T_true = synthetic.perturb(np.eye(4), np.radians(20), 20.0, pts.mean(0), rng)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    model = (jnp.asarray(pts @ T_true[:3, :3].T + T_true[:3, 3], dtype), jnp.asarray(nrm, dtype))
    return jnp.asarray(pts, dtype), T_true, model


def test_point_to_point_recovers_a_known_pose_from_exact_correspondences():
    with jax.enable_x64(True):
        P, T_true, model = _indexed_pairs(jnp.float64)
        c = np.asarray(P).mean(0)
        cfg = icp.ICPConfig(metric="point_to_point", max_iterations=30, step_tol_mm=1e-9, step_tol_rad=1e-11,
                            max_distance_mm=1e3)
        T0 = synthetic.perturb(T_true, np.radians(15), 15.0, c, np.random.default_rng(1))
        r = icp.icp(model, P, None, jnp.asarray(T0), cfg=cfg, correspond=_indexed)
        dmm, ddeg = synthetic.pose_error(np.asarray(r.pose), T_true, c)
        assert dmm < 1e-4 and np.radians(ddeg) < 1e-5, (dmm, ddeg)
        assert bool(r.converged) and int(r.iterations) < 15 and float(r.rmse_mm) < 1e-6
        assert synthetic.pose_error(T0, T_true, c)[1] > 5.0


def test_point_to_point_normal_equations_are_point_to_plane_summed_over_three_axes():
    with jax.enable_x64(True):
        P, T_true, (Q, _) = _indexed_pairs(jnp.float64, n=50)
        pp = icp._prepare(P, jnp.linspace(0.5, 1.0, 50), None)
        A = jnp.asarray(synthetic.perturb(T_true, np.radians(5), 5.0, np.zeros(3), np.random.default_rng(2)))
        cfg = icp.ICPConfig(max_distance_mm=1e3)
        args = (A, pp.pc, pp.w0, pp.valid, None, pp.centroid)
        p2p = icp._normal_equations(_indexed, (Q, jnp.zeros_like(Q)), *args, cfg._replace(metric="point_to_point"))
        axes = [icp._normal_equations(_indexed, (Q, jnp.broadcast_to(jnp.eye(3)[k], Q.shape)), *args, cfg)
                for k in range(3)]
        np.testing.assert_allclose(p2p.H, sum(a.H for a in axes), rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(p2p.g, sum(a.g for a in axes), rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(p2p.wsq, sum(float(jnp.sum(a.w * a.r ** 2)) for a in axes), rtol=1e-10)


def test_point_to_point_robust_kernel_weighs_the_signed_distance():
    with jax.enable_x64(True):
        P, T_true, (Q, N) = _indexed_pairs(jnp.float64, n=40)
        Q = Q + 2.0 * jnp.asarray(np.random.default_rng(3).normal(size=Q.shape))  # matches 0-7 mm off
        pp = icp._prepare(P, None, jnp.asarray(T_true))
        A = pp.T0 @ icp._translation(pp.centroid)
        cfg = icp.ICPConfig(metric="point_to_point", kernel="huber", kernel_scale_mm=1.5, kernel_scale_behind_mm=3.0,
                            max_distance_mm=1e3)
        M, w, gate, _ = icp._evaluate(_indexed, (Q, N), A, pp.pc, pp.w0, pp.valid, cfg)
        d = np.asarray(P) @ T_true[:3, :3].T + T_true[:3, 3] - np.asarray(Q)
        dist, r = np.linalg.norm(d, axis=1), np.sum(np.asarray(N) * d, 1)
        k = np.where(r < 0, 3.0, 1.5)
        np.testing.assert_allclose(w, np.minimum(1.0, k / dist), rtol=1e-9)
        np.testing.assert_allclose(M[-1], r, atol=1e-9)  # the point-to-plane residual, for rmse_mm
        assert bool(jnp.all(gate))


def test_point_to_point_reports_the_point_to_plane_rmse():
    P, T_true, (Q, N) = _indexed_pairs(jnp.float32)
    model = (Q + 0.5 * jnp.asarray(np.random.default_rng(4).normal(size=Q.shape), jnp.float32), N)
    T0 = jnp.asarray(T_true, jnp.float32)
    cfg = icp.ICPConfig(max_iterations=0, max_distance_mm=1e3)
    plane = icp.icp(model, P, None, T0, cfg=cfg, correspond=_indexed)
    point = icp.icp(model, P, None, T0, cfg=cfg._replace(metric="point_to_point"), correspond=_indexed)
    assert int(point.n_inliers) == int(plane.n_inliers) == len(P)
    np.testing.assert_allclose(float(point.rmse_mm), float(plane.rmse_mm), rtol=1e-6)
    assert 0.4 < float(point.rmse_mm) < 0.6  # ~ the 0.5 mm noise along the normals
    assert not np.allclose(np.asarray(point.hessian), np.asarray(plane.hessian), rtol=0.1)  # its own objective's
    # sigma^2 per scalar residual: the 0.5 mm noise of each coordinate
    s2 = float(np.linalg.eigvalsh(np.asarray(point.covariance @ point.hessian, np.float64)).mean())
    assert 0.2 < s2 < 0.3, s2


def test_point_to_point_batches_under_vmap_like_the_loop():
    P, T_true, model = _indexed_pairs(jnp.float32)
    c = np.asarray(P).mean(0)
    rng = np.random.default_rng(5)
    T0 = jnp.asarray(np.stack([synthetic.perturb(T_true, np.radians(5), 5, c, rng) for _ in range(3)]), jnp.float32)
    cfg = icp.ICPConfig(metric="point_to_point", max_distance_mm=1e3)
    batch = icp.icp_batch(model, P, None, T0, cfg=cfg, correspond=_indexed)
    for k in range(3):
        single = icp.icp(model, P, None, T0[k], cfg=cfg, correspond=_indexed)
        np.testing.assert_allclose(batch.pose[k], single.pose, atol=2e-4)
        assert int(batch.iterations[k]) == int(single.iterations)
        assert synthetic.pose_error(np.asarray(single.pose), T_true, c)[0] < 1e-2


def test_an_unknown_metric_is_refused():
    P, _, model = _indexed_pairs(jnp.float32, n=20)
    with pytest.raises(icp.RegistrationError, match="unknown ICP metric 'point_to_line'.*point_to_point"):
        icp.icp(model, P, cfg=icp.ICPConfig(metric="point_to_line"), correspond=_indexed)


def test_the_configs_metric_reaches_every_icp_they_build():
    from mreg.config import load_config
    from mreg.configs import CONFIGS_DIR
    from mreg.registration import register_cli
    from mreg.tracking import pipeline

    track = load_config(CONFIGS_DIR / "track.py", ["icp.metric=point_to_point"])
    assert pipeline.icp_config(track.icp).metric == "point_to_point"  # the tracked ICP
    assert pipeline.global_config(track).icp.metric == "point_to_point"  # the initialisation's
    assert pipeline.icp_config(load_config(CONFIGS_DIR / "track.py").icp).metric == "point_to_plane"
    register = load_config(CONFIGS_DIR / "register.py", ["icp.metric=point_to_point"])
    assert register_cli.global_config(register).icp.metric == "point_to_point"
    assert register_cli.icp_config(register).metric == "point_to_point"


@pytest.mark.slow
def test_point_to_point_implicit_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        P, T_true, (Q, N) = _indexed_pairs(jnp.float64, n=60)
        model = (Q + 0.5 * jnp.asarray(np.random.default_rng(6).normal(size=Q.shape)), N)  # a nonzero residual
        cfg = icp.ICPConfig(metric="point_to_point", max_iterations=30, step_tol_mm=1e-10, step_tol_rad=1e-12,
                            damping=0.0, max_distance_mm=1e3)
        w = jnp.asarray(np.random.default_rng(7).uniform(0.5, 1.0, len(P)))
        T0 = jnp.asarray(T_true)
        M = jnp.asarray(np.random.default_rng(8).standard_normal((3, 4)))
        loss = lambda pose: jnp.sum(pose[:3, :] * M)  # noqa: E731
        gp, gw = jax.grad(lambda p, ww: loss(diff.implicit_pose(model, p, ww, T0, cfg, _indexed)), (0, 1))(P, w)
        rng = np.random.default_rng(9)
        Vp, Vw = jnp.asarray(rng.standard_normal(P.shape)), jnp.asarray(rng.standard_normal(w.shape))
        f = lambda p, ww: float(loss(icp.icp(model, p, ww, T0, cfg=cfg, correspond=_indexed).pose))  # noqa: E731
        eps = 1e-5
        fd_p = (f(P + eps * Vp, w) - f(P - eps * Vp, w)) / (2 * eps)
        fd_w = (f(P, w + eps * Vw) - f(P, w - eps * Vw)) / (2 * eps)
        assert abs(float(jnp.sum(gp * Vp)) - fd_p) < 1e-6 * max(1.0, abs(fd_p)), (float(jnp.sum(gp * Vp)), fd_p)
        assert abs(float(jnp.sum(gw * Vw)) - fd_w) < 1e-6 * max(1.0, abs(fd_w)), (float(jnp.sum(gw * Vw)), fd_w)
