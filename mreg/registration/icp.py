"""Gauss-Newton ICP on SE(3), point-to-plane (the default) or point-to-point; jitted, fixed shapes, vmap-able.

What is solved for: ``pose = T_model_points``, the transform mapping the input points'
frame into the model frame. For camera-frame points of the femur that is
``T_femur_cam`` (so ``T_cam_femur = se3.inverse(pose)``); the initial guess ``T_init`` is
the same kind of transform.

Residuals (``metric``): point-to-plane ``r_i = n_i . (T p_i - q_i)`` (the paper's), or
point-to-point, the vector ``T p_i - q_i`` (three scalar residuals per point, along the model
frame's axes), with ``(q_i, n_i)`` the correspondence of ``T p_i`` (closest-point field by
default). The point-to-point normal equations are the point-to-plane ones summed over the three
axes of the model frame as normals; they are assembled from the weighted moments of the points
and of their residual vectors (one 8 x 8 product per evaluation). Weights: input weight (segmentation
probability, 0 = invalid) x robust kernel weight x inlier gate (distance to the match
below ``max_distance_mm``, optionally only the closest ``trim_keep`` fraction, and with
``min_normal_cos`` only pairs whose normals agree: ``correspondences.normal_compatible`` of
the model normal and the point's own normal, ``normals``). The kernel may be
occlusion-aware (``kernel_scale_behind_mm``, kernels.py); point-to-point weighs a point by the
kernel of its distance ``|T p_i - q_i|``, signed as its point-to-plane residual (so the scale
behind the surface still applies to the points behind it). A prior term (``prior``: a
``priors.HipPrior``, ``priors.PosePrior`` or a tuple of them) adds its Hessian and gradient
to the data term's (priors.py). Damped
normal equations ``(H + lambda diag(H)) delta = -g`` and ``T <- T @ exp(delta)`` with the
(v, w) ordering of mreg.geometry.se3 (v in mm, w in rad). Internally the points are
centred on their weighted centroid (better conditioning in float32); the returned
Hessian and covariance are those of the solved objective, for a right perturbation of the
returned pose, ``pose @ exp(delta)``, in the (v, w) ordering. ``rmse_mm`` is the RMS
point-to-plane residual of the inliers whatever the metric: the decision compares it with the
depth noise expected along the model normals (decision.expected_residual_mm).

Stopping: when the pending step has ``|delta_v| < step_tol_mm`` and ``|delta_w| <
step_tol_rad`` (that last step is not applied), or after ``max_iterations`` steps, in a
lax.while_loop (under vmap the batch runs until all have stopped, each one frozen once it
has). Every applied step is followed by one evaluation at the new pose, so the returned
pose, Hessian, residual statistics and inliers all belong to the same pose, and a run of
k steps costs k + 1 evaluations. ``fixed_iterations=True`` runs all iterations with
masked updates in a fori_loop, so that reverse-mode autodiff can unroll it.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mreg.geometry import se3
from mreg.registration import correspondences
from mreg.registration import field
from mreg.registration.kernels import check_kernel, kernel_weight
from mreg.registration.priors import prior_normal_equations

# status bits
OK = 0
TOO_FEW_POINTS = 1
NAN_INPUT = 2
DEGENERATE = 4
OUTSIDE_FIELD = 8
NOT_CONVERGED = 16
FEW_INLIERS = 32

STATUS_MESSAGES = {
    TOO_FEW_POINTS: "fewer than {min_points} valid points (weight > 0, finite): a pose needs at least 6",
    NAN_INPUT: "input holds NaN/inf (points with positive weight, weights or the initial pose); those points were ignored",
    DEGENERATE: "degenerate geometry: the point set is (nearly) planar or linear, or the Gauss-Newton Hessian is "
                "ill-conditioned, so some pose directions are unconstrained",
    OUTSIDE_FIELD: "too many points fall outside the closest-point field (initial pose far off, or wrong model/region)",
    NOT_CONVERGED: "did not converge within max_iterations (step still above tolerance)",
    FEW_INLIERS: "too few inliers at the final pose (fitness below min_fitness)",
}
FAILURE_MASK = TOO_FEW_POINTS | DEGENERATE | OUTSIDE_FIELD | FEW_INLIERS  # a pose not to be trusted


class RegistrationError(ValueError):
    """A registration whose input or result cannot be used; the message says why."""


METRICS = ("point_to_plane", "point_to_point")


class ICPConfig(NamedTuple):
    """Static solver settings (hashable; one compiled function per distinct config).

    correspondence: "field_nearest" | "field_trilinear" | "vertex_nn" | "vertex_kdtree".
    kernel_scale_behind_mm: the kernel's scale for residuals behind the model surface (None: kernel_scale_mm).
    min_normal_cos: pairs need |model normal . point normal| >= this (None: no normal gate; needs normals).
    metric: the objective, "point_to_plane" (the paper's) | "point_to_point" (see the module docstring).
    """

    max_iterations: int = 30
    step_tol_mm: float = 1e-2   # the nearest-voxel field's correspondence flips leave limit cycles of steps up
    step_tol_rad: float = 1e-4  # to ~0.08 mm / 2e-4 rad; 99 % of good registrations meet these within 30 steps
    max_distance_mm: float = 10.0
    trim_keep: float = 1.0
    kernel: str = "l2"
    kernel_scale_mm: float = 1.0
    damping: float = 1e-6
    correspondence: str = "field_nearest"
    fixed_iterations: bool = False
    min_points: int = 6
    max_outside_fraction: float = 0.5
    min_fitness: float = 0.0
    max_condition: float = 1e7
    min_thickness_mm: float = 0.3
    kernel_scale_behind_mm: Optional[float] = None
    min_normal_cos: Optional[float] = None
    metric: str = "point_to_plane"


class ICPResult(NamedTuple):
    """Output of icp(); batched along leading axes under vmap."""

    pose: jax.Array          # (4, 4) T_model_points
    n_inliers: jax.Array     # () int32, points used at the final pose
    n_valid: jax.Array       # () int32, input points with weight > 0 and finite
    n_outside: jax.Array     # () int32, valid points outside the field at the final pose
    fitness: jax.Array       # () n_inliers / n_valid
    rmse_mm: jax.Array       # () RMS point-to-plane residual of the inliers (whatever the metric)
    hessian: jax.Array       # (6, 6) J^T W J of the solved objective at the final pose (right perturbation, (v, w))
    covariance: jax.Array    # (6, 6) sigma^2 H^-1, sigma^2 = weighted variance of its scalar residuals
    condition: jax.Array     # () condition number of the scaled Hessian
    radius_mm: jax.Array     # () weighted RMS distance of the valid points from their centroid
    thickness_mm: jax.Array  # () their smallest weighted standard deviation (0 for a plane)
    iterations: jax.Array    # () int32
    converged: jax.Array     # () bool
    status: jax.Array        # () int32 bit mask of the flags above (0 = OK)


def status_messages(status, cfg=ICPConfig()):
    """Human-readable messages for a status bit mask (empty list when OK)."""
    s = int(status)
    return [m.format(min_points=cfg.min_points) for bit, m in STATUS_MESSAGES.items() if s & bit]


def check_result(result, cfg=ICPConfig()):
    """Raise RegistrationError if the (unbatched) result carries a failure flag; return it otherwise."""
    s = int(result.status)
    if s & FAILURE_MASK:
        raise RegistrationError("registration failed: " + "; ".join(status_messages(s & FAILURE_MASK, cfg)))
    return result


def _translation(c):
    return se3.from_rt(jnp.eye(3, dtype=c.dtype), c)


def _corr_soa(correspond, model, xT):
    """Correspondences in structure-of-arrays layout: xT (3, N) -> qT (3, N), nT (3, N), ok (N,).

    The nearest-voxel field has a native (3, N) path (XLA on CPU vectorises along the minor axis).
    """
    if correspond is correspondences.field_nearest:
        return field.lookup_nearest_soa(model, xT)
    q, n, ok = correspond(model, xT.T)
    return q.T, n.T, ok


def _evaluate(correspond, model, A, pcT, w0, valid, cfg, normals_T=None):
    """Correspondences and weighted residuals at pose A for centred points pcT (3, N) (their normals
    normals_T (3, N), used by the normal gate).

    Returns (M, w (N,), gate (N,), inside (N,)), M zero off the gate and its last row the point-to-plane
    residual: point_to_plane M (7, N) = Jacobian rows then residual; point_to_point M (8, N) = rows
    (1, p, e, r), p the centred point and e = R^T (T p - q) its residual vector in the points' frame.
    """
    R, t = A[:3, :3], A[:3, 3]
    xT = R @ pcT + t[:, None]
    qT, nT, inside = _corr_soa(correspond, model, xT)
    d = xT - qT
    dist2 = jnp.sum(d * d, 0)
    r = jnp.sum(nT * d, 0)
    gate = valid & inside & (dist2 <= cfg.max_distance_mm ** 2) & jnp.isfinite(r)
    m = R.T @ nT  # normals in the points' frame (3, N)
    if cfg.min_normal_cos is not None:
        gate = gate & correspondences.normal_compatible(m, normals_T, cfg.min_normal_cos, axis=0)
    if cfg.trim_keep < 1.0:
        dg = jnp.where(gate, dist2, jnp.inf)
        k = jnp.clip(jnp.floor(cfg.trim_keep * jnp.sum(gate)).astype(jnp.int32) - 1, 0, dist2.shape[0] - 1)
        gate = gate & (dist2 <= jnp.sort(dg)[k])
    r = jnp.where(gate, r, 0.0)
    w = jnp.where(gate, w0, 0.0)
    p0, p1, p2 = pcT[0], pcT[1], pcT[2]
    if cfg.metric == "point_to_point":
        if cfg.kernel != "l2":
            dist = jnp.where(gate, jnp.copysign(jnp.sqrt(jnp.maximum(dist2, 1e-30)), r), 0.0)
            w = w * kernel_weight(dist, cfg.kernel, cfg.kernel_scale_mm, cfg.kernel_scale_behind_mm)
        e = R.T @ d
        M = jnp.stack([jnp.ones_like(p0), p0, p1, p2, e[0], e[1], e[2], r], 0)
        return jnp.where(gate[None, :], M, 0.0), w, gate, inside
    if cfg.kernel != "l2":
        w = w * kernel_weight(r, cfg.kernel, cfg.kernel_scale_mm, cfg.kernel_scale_behind_mm)
    cx = p1 * m[2] - p2 * m[1]
    cy = p2 * m[0] - p0 * m[2]
    cz = p0 * m[1] - p1 * m[0]
    M = jnp.stack([m[0], m[1], m[2], cx, cy, cz, r], 0)
    M = jnp.where(gate[None, :], M, 0.0)
    return M, w, gate, inside


class _Evaluation(NamedTuple):
    """One Gauss-Newton evaluation at a pose: normal equations and the per-point terms behind them."""

    H: jax.Array       # (6, 6) J^T W J (+ prior term)
    g: jax.Array       # (6,) J^T W r (+ prior term)
    r: jax.Array       # (N,) point-to-plane residual (0 off the gate)
    w: jax.Array       # (N,) total weight (0 off the gate)
    gate: jax.Array    # (N,) bool, inlier
    inside: jax.Array  # (N,) bool, inside the field
    wsq: Optional[jax.Array] = None  # () point_to_point: sum_i w_i |T p_i - q_i|^2 (None for point_to_plane)


def _normal_equations(correspond, model, A, pc, w0, valid, prior, centroid, cfg, normals_T=None):
    M, w, gate, inside = _evaluate(correspond, model, A, pc, w0, valid, cfg, normals_T)
    MtM = jnp.sum((M * w[None, :])[:, None, :] * M[None, :, :], -1)  # (7, 7) or (8, 8); a fused reduce
    wsq = None
    if cfg.metric == "point_to_point":
        H, g, wsq = _point_to_point_normal_equations(MtM)
    else:
        H, g = MtM[:6, :6], MtM[:6, 6]
    if prior is not None:
        Hp, gp, _ = prior_normal_equations(prior, A, centroid)
        H, g = H + Hp, g + gp
    return _Evaluation(H, g, M[-1], w, gate, inside, wsq)


def _point_to_point_normal_equations(S):
    """(H (6, 6), g (6,), sum w |e|^2) of point-to-point from the weighted moments S (8, 8) of the rows
    (1, p, e, r) (_evaluate).

    The Jacobian of a point's residual vector for a right step (v, w) is R [I, -skew(p)], so
    J^T J = [[I, -skew(p)], [skew(p), |p|^2 I - p p^T]] and J^T (T p - q) = (e, p x e).
    """
    sw, s, P, ge, C = S[0, 0], S[0, 1:4], S[1:4, 1:4], S[0, 4:7], S[1:4, 4:7]  # C = sum w p e^T
    eye = jnp.eye(3, dtype=S.dtype)
    K = se3.skew(s)
    H = jnp.block([[sw * eye, -K], [K, jnp.trace(P) * eye - P]])
    gw = jnp.stack([C[1, 2] - C[2, 1], C[2, 0] - C[0, 2], C[0, 1] - C[1, 0]])  # sum w p x e
    return H, jnp.concatenate([ge, gw]), jnp.trace(S[4:7, 4:7])


def _step(H, g, cfg):
    dim = H.shape[0]
    Hd = H + cfg.damping * jnp.diag(jnp.diag(H)) + 1e-12 * jnp.trace(H) * jnp.eye(dim, dtype=H.dtype)
    delta = -jnp.linalg.solve(Hd, g)
    return jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)


def _small(delta, cfg):
    return (jnp.linalg.norm(delta[:3]) < cfg.step_tol_mm) & (jnp.linalg.norm(delta[3:]) < cfg.step_tol_rad)


def _point_sums(rows, dtype):
    """Sums over the point axis of a list of (N,) arrays (bools count as 0/1), as one matrix-vector
    product (K,). XLA on CPU runs one dot far faster than a chain of separate 1-D reductions."""
    Q = jnp.stack([jnp.asarray(x).astype(dtype) for x in rows], 0)
    return Q @ jnp.ones(Q.shape[1], Q.dtype)


class _Prepared(NamedTuple):
    """Input points made ready for the loop: centred, masked, with their summary statistics."""

    pc: jax.Array         # (3, N) points minus the weighted centroid (0 where not valid)
    w0: jax.Array         # (N,) input weights (0 where not valid)
    valid: jax.Array      # (N,) bool: weight > 0 and finite
    centroid: jax.Array   # (3,) weighted centroid (mm)
    T0: jax.Array         # (4, 4) initial pose (identity if it was not finite)
    nan_flag: jax.Array   # () bool: NaN/inf among the used inputs
    n_valid: jax.Array    # () int32
    thickness: jax.Array  # () smallest weighted standard deviation of the points (mm; 0 for a plane)
    radius: jax.Array     # () weighted RMS distance from the centroid (mm)


def _prepare(points, weights, T_init):
    points = jnp.asarray(points)
    dtype = points.dtype if points.dtype in (jnp.float32, jnp.float64) else jnp.float32
    pT = points.astype(dtype).T  # (3, N)
    n = pT.shape[1]
    weights = jnp.ones(n, dtype) if weights is None else jnp.asarray(weights, dtype)
    T_init = jnp.eye(4, dtype=dtype) if T_init is None else jnp.asarray(T_init, dtype)
    finite_p = jnp.isfinite(pT[0]) & jnp.isfinite(pT[1]) & jnp.isfinite(pT[2])
    finite_w = jnp.isfinite(weights)
    valid = finite_p & finite_w & (weights > 0)
    w0 = jnp.where(valid, weights, 0.0)
    p = jnp.where(valid[None, :], pT, 0.0)
    bad = (~finite_p & finite_w & (weights > 0)) | ~finite_w
    s = _point_sums([w0, w0 * p[0], w0 * p[1], w0 * p[2], bad, valid], dtype)
    wsum = jnp.maximum(s[0], 1e-30)
    centroid = s[1:4] / wsum
    pc = jnp.where(valid[None, :], p - centroid[:, None], 0.0)
    cov = (pc * w0[None, :]) @ pc.T / wsum
    T_ok = jnp.all(jnp.isfinite(T_init))
    return _Prepared(pc=pc, w0=w0, valid=valid, centroid=centroid, T0=jnp.where(T_ok, T_init, jnp.eye(4, dtype=dtype)),
                     nan_flag=(s[4] > 0) | ~T_ok, n_valid=s[5].astype(jnp.int32),
                     thickness=jnp.sqrt(jnp.maximum(_min_eig_sym3(cov), 0.0)), radius=jnp.sqrt(jnp.trace(cov)))


def _min_eig_sym3(A):
    """Smallest eigenvalue of a symmetric 3x3 matrix in closed form (trigonometric method).

    On the CPU this is much cheaper inside the jitted solver than a LAPACK eigvalsh call;
    absolute error ~1e-7 x trace(A) in float32.
    """
    a, b, c, d, e, f = A[0, 0], A[1, 1], A[2, 2], A[0, 1], A[0, 2], A[1, 2]
    q = (a + b + c) / 3.0
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * (d * d + e * e + f * f)
    p = jnp.sqrt(jnp.maximum(p2 / 6.0, 1e-30))
    B = (A - q * jnp.eye(3, dtype=A.dtype)) / p
    det = (B[0, 0] * (B[1, 1] * B[2, 2] - B[1, 2] * B[2, 1]) - B[0, 1] * (B[1, 0] * B[2, 2] - B[1, 2] * B[2, 0])
           + B[0, 2] * (B[1, 0] * B[2, 1] - B[1, 1] * B[2, 0]))
    phi = jnp.arccos(jnp.clip(det / 2.0, -1.0, 1.0)) / 3.0
    return q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)


def solve_centred(correspond, model, pc, w0, valid, centroid, A0, prior, cfg, enough=True, normals_T=None):
    """The Gauss-Newton loop on the centred pose A (T p = A (p - centroid)).

    Each iteration applies the pending step and evaluates the new pose; the loop stops when
    the pending step is below tolerance (that step is not applied), so the returned pose and
    its evaluation (Hessian, residuals, inliers) belong together and no evaluation is wasted.
    Returns (A, evaluation at A, iterations = steps applied, converged).
    """
    ev0 = _normal_equations(correspond, model, A0, pc, w0, valid, prior, centroid, cfg, normals_T)
    stopped = lambda delta: ~enough | _small(delta, cfg)  # noqa: E731  (too few points: never step)

    def body(state):
        A, ev, delta, it = state
        stop = stopped(delta)  # always False under the while_loop; masks the fixed-count loop
        A = jnp.where(stop, A, A @ se3.exp(delta))
        ev = _normal_equations(correspond, model, A, pc, w0, valid, prior, centroid, cfg, normals_T)
        return A, ev, _step(ev.H, ev.g, cfg), it + jnp.where(stop, 0, 1).astype(jnp.int32)

    state = (A0, ev0, _step(ev0.H, ev0.g, cfg), jnp.int32(0))
    if cfg.fixed_iterations:
        state = jax.lax.fori_loop(0, cfg.max_iterations, lambda i, s: body(s), state)
    else:
        state = jax.lax.while_loop(lambda s: (s[3] < cfg.max_iterations) & ~stopped(s[2]), body, state)
    A, ev, delta, it = state
    return A, ev, it, _small(delta, cfg)


def _icp(correspond, model, points, weights, T_init, prior, cfg, normals=None):
    pp = _prepare(points, weights, T_init)
    pc, w0, valid, centroid, n_valid = pp.pc, pp.w0, pp.valid, pp.centroid, pp.n_valid
    dtype = pc.dtype
    A0 = pp.T0 @ _translation(centroid)
    enough = n_valid >= cfg.min_points
    normals_T = None
    if normals is not None:
        normals_T = jnp.where(valid[None, :], jnp.asarray(normals, dtype).T, 0.0)
    A, ev, iters, conv = solve_centred(correspond, model, pc, w0, valid, centroid, A0, prior, cfg, enough, normals_T)
    H, r, w, gate = ev.H, ev.r, ev.w, ev.gate

    s = _point_sums([gate, valid & ~ev.inside, r * r, w, w * r * r], dtype)
    n_inl = s[0].astype(jnp.int32)
    n_out = s[1].astype(jnp.int32)
    fitness = n_inl / jnp.maximum(n_valid, 1)
    rmse = jnp.sqrt(s[2] / jnp.maximum(n_inl, 1))  # r is 0 off the gate

    # Hessian for a right perturbation of pose = A @ Tr(-c): delta_A = Ad(Tr(-c)) delta_pose
    Ad = se3.adjoint(_translation(-centroid))
    H_pose = Ad.T @ H @ Ad
    if cfg.metric == "point_to_point":  # three scalar residuals a point
        sigma2 = ev.wsq / 3.0 / jnp.maximum(s[3], 1e-30) * 3 * n_inl / jnp.maximum(3 * n_inl - 6, 1)
    else:
        sigma2 = s[4] / jnp.maximum(s[3], 1e-30) * n_inl / jnp.maximum(n_inl - 6, 1)
    # invert the well-conditioned centred Hessian, then map: cov_pose = Ad^-1 cov_A Ad^-T
    Adinv = se3.adjoint(_translation(centroid))
    cov_A = sigma2 * jnp.linalg.inv(H + 1e-12 * jnp.trace(H) * jnp.eye(6, dtype=dtype))
    cov = Adinv @ cov_A @ Adinv.T

    L = jnp.maximum(pp.radius, 1e-6)
    S = jnp.concatenate([jnp.ones(3, dtype), jnp.full(3, 1.0, dtype) / L])
    ev_s = jnp.linalg.eigvalsh(H * S[:, None] * S[None, :])
    cond = ev_s[-1] / jnp.maximum(ev_s[0], ev_s[-1] * 1e-30 + 1e-30)
    degenerate = (pp.thickness < cfg.min_thickness_mm) | (cond > cfg.max_condition) | ~jnp.all(jnp.isfinite(ev_s))

    status = (jnp.where(enough, 0, TOO_FEW_POINTS) | jnp.where(pp.nan_flag, NAN_INPUT, 0)
              | jnp.where(enough & degenerate, DEGENERATE, 0)
              | jnp.where(n_out > cfg.max_outside_fraction * n_valid, OUTSIDE_FIELD, 0)
              | jnp.where(enough & ~conv, NOT_CONVERGED, 0)
              | jnp.where(enough & (fitness < cfg.min_fitness), FEW_INLIERS, 0)
              | jnp.where(enough & (n_inl < cfg.min_points), FEW_INLIERS, 0)).astype(jnp.int32)
    pose = A @ _translation(-centroid)
    return ICPResult(pose=pose, n_inliers=n_inl, n_valid=n_valid, n_outside=n_out, fitness=fitness, rmse_mm=rmse,
                     hessian=H_pose, covariance=cov, condition=cond, radius_mm=pp.radius,
                     thickness_mm=pp.thickness, iterations=iters, converged=conv, status=status)


def check_metric(metric):
    """Raise RegistrationError for an unknown ICP metric (ICPConfig.metric)."""
    if metric not in METRICS:
        raise RegistrationError(f"unknown ICP metric {metric!r}; known: {', '.join(METRICS)}")


@functools.partial(jax.jit, static_argnames=("cfg", "correspond"))
def icp(model, points, weights=None, T_init=None, prior=None, cfg=ICPConfig(), correspond=None, normals=None):
    """Register points to the model; jitted (cfg and correspond static).

    model: a ClosestPointField (field_* correspondences) or a VertexModel (vertex_nn).
    points: (N, 3) mm in the points' frame (camera). weights: (N,) >= 0, e.g. segmentation
    probability; 0 (or a NaN point) = not a point. T_init: (4, 4) initial T_model_points
    (identity if None). prior: optional prior term (priors.HipPrior, priors.PosePrior, or a
    tuple of them). correspond: override the correspondence function (e.g.
    correspondences.mesh_exact_correspond(...)). normals: (N, 3) unit normals of the points
    (points' frame), needed by ``cfg.min_normal_cos``. Returns ICPResult.
    """
    check_kernel(cfg.kernel, cfg.kernel_scale_mm, cfg.kernel_scale_behind_mm)
    check_metric(cfg.metric)
    if correspond is None:
        if cfg.correspondence not in correspondences.CORRESPONDENCES:
            raise RegistrationError(f"unknown correspondence {cfg.correspondence!r}; known: {sorted(correspondences.CORRESPONDENCES)}")
        correspond = correspondences.CORRESPONDENCES[cfg.correspondence]
    if points.ndim != 2 or points.shape[-1] != 3:
        raise RegistrationError(f"points must have shape (N, 3), got {points.shape}")
    if cfg.min_normal_cos is not None and (normals is None or normals.shape != points.shape):
        raise RegistrationError(f"the normal gate (min_normal_cos) needs normals of the points' shape {points.shape}")
    return _icp(correspond, model, points, weights, T_init, prior, cfg, normals)


def icp_batch(model, points, weights=None, T_init=None, prior=None, cfg=ICPConfig(), correspond=None, masked=False):
    """icp vmapped over leading axes: points (B, N, 3) and/or T_init (B, 4, 4) (the other is shared).

    The batched while_loop runs until the slowest member stops, each member frozen once it has
    converged (results equal the unbatched ones). masked=True runs exactly max_iterations masked
    steps in a fori_loop instead (same results; no per-iteration batched predicate).
    """
    if masked:
        cfg = cfg._replace(fixed_iterations=True)
    points = jnp.asarray(points)
    pb = points.ndim == 3
    tb = T_init is not None and jnp.ndim(T_init) == 3
    wb = weights is not None and jnp.ndim(weights) == 2
    fn = lambda p, w, T: icp(model, p, w, T, prior, cfg, correspond)
    return jax.vmap(fn, in_axes=(0 if pb else None, 0 if wb else None, 0 if tb else None))(points, weights, T_init)


POINT_BUCKETS = (256, 512, 1024, 2048, 4096, 8192, 16384, 32768)


def bucket_size(n, buckets=POINT_BUCKETS):
    """The smallest bucket >= n; past the largest, the next multiple of the largest."""
    for b in buckets:
        if n <= b:
            return int(b)
    top = int(buckets[-1])
    return -(-int(n) // top) * top


def pad_points(points, weights=None, buckets=POINT_BUCKETS):
    """Pad points (N, 3) and weights (N,) with zero-weight points up to ``bucket_size(N)``.

    A padded point (0, 0, 0) of weight 0 is not a point to the solver, so the result equals the
    unpadded one, while every N in a bucket shares one compiled ICP. NumPy in, NumPy out (the
    dtype kept; weights default to ones).
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise RegistrationError(f"points must have shape (N, 3), got {p.shape}")
    w = np.ones(len(p), p.dtype if p.dtype.kind == "f" else np.float32) if weights is None else np.asarray(weights)
    if w.shape != (len(p),):
        raise RegistrationError(f"weights shape {w.shape} does not match {len(p)} points")
    m = bucket_size(len(p), buckets) - len(p)
    return np.concatenate([p, np.zeros((m, 3), p.dtype)]), np.concatenate([w, np.zeros(m, w.dtype)])


def to_numpy(result):
    """ICPResult of JAX arrays -> same NamedTuple of NumPy values, the pose in float64."""
    r = jax.tree_util.tree_map(np.asarray, result)
    return r._replace(pose=r.pose.astype(np.float64))


def summary(result, cfg=ICPConfig()):
    """A JSON-ready dict of an unbatched result, with status messages."""
    r = to_numpy(result)
    return {
        "T_model_points": r.pose.tolist(), "n_inliers": int(r.n_inliers), "n_valid": int(r.n_valid),
        "n_outside": int(r.n_outside), "fitness": float(r.fitness), "rmse_mm": float(r.rmse_mm),
        "iterations": int(r.iterations), "converged": bool(r.converged), "condition": float(r.condition),
        "radius_mm": float(r.radius_mm), "thickness_mm": float(r.thickness_mm),
        "covariance": r.covariance.tolist(), "status": int(r.status), "messages": status_messages(r.status, cfg),
        "ok": not (int(r.status) & FAILURE_MASK),
    }
