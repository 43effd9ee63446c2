"""Gradients of the registered pose with respect to the input points and weights.

Two ways:
- ``implicit_pose``: a custom_vjp through the fixed point. At convergence the gradient of
  the objective E(xi) = 1/2 sum_i w_i k_i (n_i . (T exp(xi) p_i - q_i))^2 (point-to-plane; point-to-point:
  1/2 sum_i w_i k_i |T exp(xi) p_i - q_i|^2, the config's ``metric``) vanishes; with the
  correspondences (q_i, n_i), the gate and the robust-kernel weights k_i frozen at the
  solution, the implicit function theorem gives d pose / d(p, w) by one 6x6 solve with
  the Hessian of E. For plain L2 that is the exact derivative of the fixed point (for
  robust kernels, the IRLS weights are held fixed). The hip prior is not included.
- ``unrolled_pose``: icp with ``fixed_iterations=True`` differentiated by ordinary
  reverse mode through every Gauss-Newton step (costs memory per iteration).
The perturbation is taken about the points' weighted centroid (better conditioned).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mreg.geometry import se3
from mreg.registration import correspondences
from mreg.registration import icp
from mreg.registration.kernels import kernel_weight


def _corr(cfg, correspond):
    return correspond if correspond is not None else correspondences.CORRESPONDENCES[cfg.correspondence]


def _frozen_objective(correspond, model, pose, points, weights, cfg):
    """Frozen correspondences at the solution and E(xi, p, w) about the centroid."""
    valid = jnp.all(jnp.isfinite(points), -1) & jnp.isfinite(weights) & (weights > 0)
    p0 = jnp.where(valid[:, None], points, 0.0)
    w0 = jnp.where(valid, weights, 0.0)
    c = jax.lax.stop_gradient(jnp.sum(w0[:, None] * p0, 0) / jnp.maximum(jnp.sum(w0), 1e-30))
    x = se3.transform_points(pose, p0)
    q, n, inside = correspond(model, x)
    d = x - q
    dist = jnp.linalg.norm(d, axis=-1)
    gate = valid & inside & (dist <= cfg.max_distance_mm)
    r = jnp.sum(n * d, -1)
    if cfg.metric == "point_to_point":  # the kernel of the distance, signed as r (icp._evaluate)
        r = jnp.copysign(dist, r)
    k = jnp.where(gate, kernel_weight(r, cfg.kernel, cfg.kernel_scale_mm), 0.0)
    q, n, k = jax.lax.stop_gradient((q, n, k))
    Tc = se3.from_rt(jnp.eye(3, dtype=pose.dtype), c)
    Tmc = se3.from_rt(jnp.eye(3, dtype=pose.dtype), -c)

    def pose_of(xi):
        return pose @ Tc @ se3.exp(xi) @ Tmc

    def energy(xi, p, w):
        p = jnp.where(valid[:, None], p, 0.0)
        w = jnp.where(valid, w, 0.0)
        e = se3.transform_points(pose_of(xi), p) - q
        if cfg.metric == "point_to_point":
            return 0.5 * jnp.sum(w * k * jnp.sum(e * e, -1))
        r = jnp.sum(n * e, -1)
        return 0.5 * jnp.sum(w * k * r * r)

    return pose_of, energy


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _implicit(model, points, weights, T_init, cfg, correspond):
    return icp.icp(model, points, weights, T_init, cfg=cfg, correspond=correspond).pose


def _implicit_fwd(model, points, weights, T_init, cfg, correspond):
    pose = icp.icp(model, points, weights, T_init, cfg=cfg, correspond=correspond).pose
    return pose, (model, points, weights, T_init, pose)


def _implicit_bwd(cfg, correspond, res, pose_bar):
    model, points, weights, T_init, pose = res
    corr = _corr(cfg, correspond)
    pose_of, energy = _frozen_objective(corr, model, pose, points, weights, cfg)
    xi0 = jnp.zeros(6, pose.dtype)
    _, vjp_pose = jax.vjp(pose_of, xi0)
    (xi_bar,) = vjp_pose(pose_bar)
    H = jax.hessian(energy)(xi0, points, weights)
    u = jnp.linalg.solve(H + 1e-12 * jnp.trace(H) * jnp.eye(6, dtype=H.dtype), xi_bar)
    grad_xi = lambda p, w: jax.grad(energy)(xi0, p, w)
    _, vjp_pw = jax.vjp(grad_xi, points, weights)
    p_bar, w_bar = vjp_pw(-u)
    zeros = lambda t: jax.tree_util.tree_map(jnp.zeros_like, t)
    return zeros(model), p_bar, w_bar, jnp.zeros_like(T_init)


_implicit.defvjp(_implicit_fwd, _implicit_bwd)


def implicit_pose(model, points, weights, T_init, cfg=icp.ICPConfig(), correspond=None):
    """Registered pose (4, 4) T_model_points, differentiable w.r.t. points (N, 3) and weights (N,)
    by implicit differentiation at the fixed point (no gradient w.r.t. T_init or the model)."""
    points = jnp.asarray(points)
    weights = jnp.ones(points.shape[0], points.dtype) if weights is None else jnp.asarray(weights, points.dtype)
    return _implicit(model, points, weights, jnp.asarray(T_init, points.dtype), cfg, correspond)


def unrolled_pose(model, points, weights, T_init, cfg=icp.ICPConfig(), correspond=None):
    """Registered pose differentiable by unrolling cfg.max_iterations masked Gauss-Newton steps."""
    return icp.icp(model, points, weights, T_init, cfg=cfg._replace(fixed_iterations=True), correspond=correspond).pose
