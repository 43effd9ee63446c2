"""Global registration of camera-frame femur points to a BoneModel, from scratch (no initial pose).

Hypotheses ``T_model_points`` (= T_femur_cam) of two kinds:

(a) the set-up prior. The camera looks at the exposed anterior distal femur: in the
    anatomical frame (x subject's right, y anterior, z proximal) its optical axis runs along
    ``-u`` with ``u = cos(a) y - sin(a) z`` (anterior tilted distally by ``a`` =
    ``prior_tilt_deg``: the twin's camera sits along the leg's 'up', the bisector of the thigh's
    and the shank's anterior, i.e. half the knee flexion, 15-45 deg at 30-90 deg), with image
    'up' along +z (towards the hip) rolled by any angle. Directions are spread over a cap of
    ``cap_deg`` about ``-u`` (``n_directions``, Fibonacci) times ``n_rolls`` rolls over the
    full turn (both senses of 'up'). The points' weighted centroid is put on the centroid of the
    model surface that faces that camera (distal vertices whose normal is within 80 deg of the
    direction to the camera).
(b) Open3D FPFH + RANSAC (``fpfh_seeds`` seeds) of the points to the distal vertices.

All hypotheses are refined by the one JAX ICP (``icp.icp_batch``, vmapped, fixed shapes):
first all of them on ``coarse_points`` points with a wide gate, then the ``n_refine`` best on
``refine_points`` points with the final settings. Every stage ranks by one cost,
``trimmed_rms_mm``: the weighted RMS of the point-to-plane residuals with each point's residual
capped at ``trim_mm`` and points outside the field counted at ``trim_mm``. The best
hypothesis is refined once more on all the points (padded to a size bucket, so a new point
count reuses a compiled solver) and judged by ``decision.decide``, with the second stage's best
cost of a hypothesis more than 5 mm / 5 deg away as the runner-up (the ambiguity test).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mreg.registration import init
from mreg.registration.decision import Decision, DecisionConfig, decide, expected_residual_mm, pose_gap
from mreg.registration.field import lookup_nearest
from mreg.registration.icp import ICPConfig, ICPResult, RegistrationError, bucket_size, icp, icp_batch, pad_points


class GlobalConfig(NamedTuple):
    """Settings of global_register (static and hashable)."""

    prior_tilt_deg: float = 30.0      # optical axis tilt from -anterior towards distal (see module docstring)
    cap_deg: float = 60.0             # half-angle of the cap of view directions about the nominal one
    n_directions: int = 24            # view directions on the cap
    n_rolls: int = 12                 # rolls about each, over the full turn
    fpfh_seeds: int = 1               # FPFH + RANSAC hypotheses (0 = none)
    fpfh_voxel_mm: float = 4.0
    fpfh_max_iteration: int = 20000
    coarse_points: int = 256          # points for the first ICP stage (all hypotheses)
    coarse_iterations: int = 10
    coarse_max_distance_mm: float = 20.0
    n_refine: int = 8                 # hypotheses kept for the second stage
    refine_points: int = 1024
    refine_iterations: int = 20
    trim_mm: float = 5.0              # residual cap of the ranking cost
    seed: int = 0                     # subsampling and RANSAC
    icp: ICPConfig = ICPConfig()      # final refinement (and the second stage's gate)
    decision: DecisionConfig = DecisionConfig()


class GlobalResult(NamedTuple):
    """What global_register found (NumPy except icp)."""

    T_femur_cam: np.ndarray     # (4, 4) float64, = T_model_points of the chosen hypothesis after refinement
    icp: ICPResult              # the final refinement (unbatched)
    decision: Decision          # accept / reject with reasons
    cost_mm: float              # trimmed_rms_mm of the final pose (all points)
    n_hypotheses: int
    method: str                 # "prior" | "fpfh": where the chosen hypothesis came from
    runner_up_cost_mm: float    # second stage: best cost of a hypothesis more than 5 mm / 5 deg from the chosen one
    candidates: np.ndarray      # (C, 4, 4) float64 the second stage's poses (distinct hypotheses), best first
    candidate_costs: np.ndarray  # (C,) their costs
    seconds: float


# ----------------------------------------------------------------------------- hypotheses


def _cap_directions(n, cap_deg):
    """n unit vectors (n, 3) spread over the cap of half-angle cap_deg about +z (Fibonacci; the first on the axis)."""
    i = np.arange(n, dtype=np.float64)
    cos_t = 1.0 - (1.0 - np.cos(np.radians(cap_deg))) * i / max(n - 1, 1)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], 1)


def prior_rotations_anat(cfg):
    """Camera orientations R_anat_cam (K, 3, 3) of the set-up prior (K = n_directions * n_rolls).

    Columns: the camera's x (right), y (down), z (optical axis) in anatomical coordinates.
    """
    a = np.radians(cfg.prior_tilt_deg)
    u = np.array([0.0, np.cos(a), -np.sin(a)])  # from the bone towards the camera
    f0 = -u
    # a basis with f0 as its third axis, image up (-y_cam) along +z_anat
    y0 = -(np.array([0.0, 0.0, 1.0]) - f0[2] * f0)
    y0 /= np.linalg.norm(y0)
    B = np.stack([np.cross(y0, f0), y0, f0], 1)  # R_anat_nominal
    out = []
    for d in _cap_directions(cfg.n_directions, cfg.cap_deg):
        f = B @ d
        up = np.array([0.0, 0.0, 1.0]) - f[2] * f
        if np.linalg.norm(up) < 1e-6:
            up = -B[:, 1]
        y = -up / np.linalg.norm(up)
        R = np.stack([np.cross(y, f), y, f], 1)
        for k in range(cfg.n_rolls):
            c, s = np.cos(2 * np.pi * k / cfg.n_rolls), np.sin(2 * np.pi * k / cfg.n_rolls)
            out.append(R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    return np.stack(out)


def visible_centroids(model, view_dirs_model, max_angle_deg=80.0):
    """Centroids (K, 3) of the distal model vertices facing each camera; view_dirs_model (K, 3) the optical axes."""
    facing = (model.distal_normals @ (-np.asarray(view_dirs_model)).T) > np.cos(np.radians(max_angle_deg))  # (M, K)
    cnt = np.maximum(facing.sum(0), 1)
    return (facing.T.astype(np.float64) @ model.distal_vertices) / cnt[:, None]


def prior_hypotheses(model, points, weights, cfg):
    """T_model_points (K, 4, 4) of the set-up prior (see the module docstring)."""
    R_model_anat = model.frame.T_femur_anat[:3, :3]
    R = R_model_anat @ prior_rotations_anat(cfg)  # R_model_cam
    c = visible_centroids(model, R[:, :, 2])
    w = np.asarray(weights, np.float64)
    pbar = (w[:, None] * np.asarray(points, np.float64)).sum(0) / max(w.sum(), 1e-12)
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = c - R @ pbar
    return T


def fpfh_hypotheses(model, points, cfg):
    """T_model_points (S, 4, 4) from Open3D FPFH + RANSAC, one per seed."""
    out = []
    for s in range(cfg.fpfh_seeds):
        T, _ = init.fpfh_ransac(points, model.distal_vertices, voxel_mm=cfg.fpfh_voxel_mm, seed=cfg.seed + s,
                                max_iteration=cfg.fpfh_max_iteration)
        out.append(T)
    return np.stack(out) if out else np.zeros((0, 4, 4))


# ----------------------------------------------------------------------------- the cost


@functools.partial(jax.jit, static_argnames=("trim_mm",))
def trimmed_rms_mm(field, points, weights, poses, trim_mm):
    """The ranking cost (K,) of poses (K, 4, 4) T_model_points for points (N, 3), weights (N,).

    sqrt(sum_i w_i min(r_i, trim)^2 / sum_i w_i), r_i = |n . (T p_i - q)| with (q, n) the field's
    closest point and normal; a point outside the field counts as trim.
    """
    def one(T):
        x = points @ T[:3, :3].T + T[:3, 3]
        q, n, inside = lookup_nearest(field, x)
        r = jnp.abs(jnp.sum(n * (x - q), -1))
        r = jnp.where(inside & jnp.isfinite(r), jnp.minimum(r, trim_mm), trim_mm)
        return jnp.sqrt(jnp.sum(weights * r * r) / jnp.maximum(jnp.sum(weights), 1e-30))

    return jax.vmap(one)(poses)


# ----------------------------------------------------------------------------- the search


def subsample(points, weights, n, seed=0):
    """n of the valid points (weight > 0, finite) drawn at random without replacement (all, padded
    with zero weight, if fewer); returns (points (n, 3) float32, weights (n,) float32)."""
    p = np.asarray(points, np.float32)
    w = np.asarray(weights, np.float32)
    ok = np.flatnonzero(np.all(np.isfinite(p), 1) & np.isfinite(w) & (w > 0))
    if len(ok) > n:
        ok = np.sort(np.random.default_rng(seed).choice(ok, n, replace=False))
    out_p, out_w = np.zeros((n, 3), np.float32), np.zeros(n, np.float32)
    out_p[:len(ok)], out_w[:len(ok)] = p[ok], w[ok]
    return out_p, out_w


@functools.partial(jax.jit, static_argnames=("cfg", "trim_mm"))
def _refine_and_rank(field, points, weights, T0, cfg, trim_mm):
    res = icp_batch(field, points, weights, T0, cfg=cfg)
    return res, trimmed_rms_mm(field, points, weights, res.pose, trim_mm)


def _distinct_best(poses, costs, k, centre, min_mm=5.0, min_deg=5.0):
    """Indices of up to k lowest-cost poses, each more than min_mm (at centre) or min_deg from those before."""
    keep = []
    for i in np.argsort(costs):
        if not np.isfinite(costs[i]):
            break
        if all(_far(poses[i], poses[j], centre, min_mm, min_deg) for j in keep):
            keep.append(int(i))
        if len(keep) == k:
            break
    return keep


def _far(Ta, Tb, centre, min_mm, min_deg):
    mm, deg = pose_gap(Ta, Tb, centre)
    return mm > min_mm or deg > min_deg


def hypotheses(model, points, weights, cfg):
    """Initial T_model_points (K, 4, 4) of the prior and of FPFH + RANSAC, and their sources (K,) str."""
    T_prior = prior_hypotheses(model, points, weights, cfg)
    T_fpfh = fpfh_hypotheses(model, points, cfg)
    return np.concatenate([T_prior, T_fpfh]), np.array(["prior"] * len(T_prior) + ["fpfh"] * len(T_fpfh))


def _stage(field, points, weights, T0, icp_cfg, trim_mm):
    """Refine T0 (K, 4, 4) on the points with icp_cfg (fixed iteration count); (poses (K, 4, 4) float64, costs (K,))."""
    res, cost = _refine_and_rank(field, jnp.asarray(points), jnp.asarray(weights), jnp.asarray(T0, jnp.float32),
                                 icp_cfg._replace(fixed_iterations=True), trim_mm)
    return np.asarray(res.pose, np.float64), np.asarray(cost, np.float64)


def search(model, points, weights, cfg):
    """The two ICP stages over all hypotheses of valid points (N, 3), weights (N,).

    Returns (poses (C, 4, 4), costs (C,), sources (C,)): the second stage's distinct hypotheses,
    lowest cost first, and the number of hypotheses.
    """
    T0, source = hypotheses(model, points, weights, cfg)
    centre = model.distal_centre
    pc, wc = subsample(points, weights, cfg.coarse_points, cfg.seed)
    c1 = cfg.icp._replace(max_iterations=cfg.coarse_iterations, max_distance_mm=cfg.coarse_max_distance_mm)
    P1, cost1 = _stage(model.field, pc, wc, T0, c1, cfg.trim_mm)
    keep = _distinct_best(P1, cost1, cfg.n_refine, centre)
    T1 = np.concatenate([P1[keep], np.tile(P1[keep[-1:]], (cfg.n_refine - len(keep), 1, 1))])  # a fixed batch size
    pr, wr = subsample(points, weights, cfg.refine_points, cfg.seed + 1)
    P2, cost2 = _stage(model.field, pr, wr, T1, cfg.icp._replace(max_iterations=cfg.refine_iterations), cfg.trim_mm)
    order = np.argsort(cost2[:len(keep)])
    return P2[order], cost2[order], source[np.asarray(keep)[order]], len(T0)


def global_register(model, points_cam, weights=None, cfg=GlobalConfig(), depth_noise_mm=None):
    """Register camera-frame points (N, 3) float32 mm (weights (N,), default ones) to a BoneModel from scratch.

    depth_noise_mm: the depth noise of the valid points (scalar or (N_valid,)); default the D415's
    at each point's depth. The decision compares the residual with the noise this gives along
    the model normals (``decision.expected_residual_mm``). Returns a GlobalResult.
    """
    t0 = time.perf_counter()
    p = np.asarray(points_cam, np.float32)
    w = np.ones(len(p), np.float32) if weights is None else np.asarray(weights, np.float32)
    if p.ndim != 2 or p.shape[1] != 3 or w.shape != (len(p),):
        raise RegistrationError(f"points must be (N, 3) with weights (N,), got {p.shape} and {w.shape}")
    ok = np.all(np.isfinite(p), 1) & np.isfinite(w) & (w > 0)
    if ok.sum() < cfg.icp.min_points:
        raise RegistrationError(f"{int(ok.sum())} valid points: too few to register")
    poses, costs, sources, n_hyp = search(model, p[ok], w[ok], cfg)
    others = [c for T, c in zip(poses[1:], costs[1:]) if _far(T, poses[0], model.distal_centre, 5.0, 5.0)]
    runner_up = float(min(others)) if others else float("inf")

    # padded to the bucket of the input's length: a new count of valid points among a fixed number of
    # inputs (the tracker's crop) reuses one compiled solver, and any input length reuses its bucket's
    pp, wp = pad_points(p[ok], w[ok], buckets=(bucket_size(len(p)),))
    res = icp(model.field, jnp.asarray(pp), jnp.asarray(wp), jnp.asarray(poses[0], jnp.float32), cfg=cfg.icp)
    cost = float(trimmed_rms_mm(model.field, jnp.asarray(pp), jnp.asarray(wp), res.pose[None], cfg.trim_mm)[0])
    noise = expected_residual_mm(model.field, p[ok], np.asarray(res.pose, np.float64), depth_noise_mm)
    dec = decide(res, noise, cfg.decision, runner_up_cost_mm=runner_up, cost_mm=float(costs[0]))
    return GlobalResult(T_femur_cam=np.asarray(res.pose, np.float64), icp=res, decision=dec, cost_mm=cost,
                        n_hypotheses=n_hyp, method=str(sources[0]), runner_up_cost_mm=runner_up,
                        candidates=poses, candidate_costs=costs, seconds=time.perf_counter() - t0)
