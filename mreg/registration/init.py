"""Automatic initialisation: multi-start ICP over a fixed set of rotations (vmapped), or Open3D FPFH + RANSAC.

Multi-start: from a rough guess ``T_guess`` (T_model_points; e.g. the nominal camera set-up, or
the identity), initial poses ``T_k = Tr(m) R_k R_guess Tr(-pbar)`` with ``pbar`` the weighted
centroid of the (segmented) points, ``m`` the model point it should land on (by default where
T_guess puts pbar; or e.g. the model's distal centroid) and ``R_k`` a fixed set of rotations
(identity plus axes spread over the sphere times angles up to ``max_angle_deg``). All starts run
as one vmapped ICP; the best has the lowest ``rmse_mm + max_distance_mm * (1 - fitness)`` (the
RMS with unmatched points counted at the gate distance) among those without a failure flag.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mreg.geometry import se3
from mreg.registration import icp


class MultiStartResult(NamedTuple):
    best: icp.ICPResult      # the chosen registration (unbatched)
    index: jax.Array         # () which start
    all: icp.ICPResult       # every start (batched)
    scores: jax.Array        # (K,) selection cost, lower is better


def fibonacci_axes(n):
    """n unit vectors (n, 3) spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def rotation_set(n_axes=21, angles_deg=(15.0, 30.0, 45.0)):
    """Fixed rotations (1 + n_axes * len(angles), 3, 3): the identity, then each axis x angle."""
    axes = fibonacci_axes(n_axes)
    w = np.concatenate([np.zeros((1, 3))] + [axes * np.radians(a) for a in angles_deg])
    return np.asarray(se3.so3_exp(w), np.float64)


def initial_poses(points, weights, rotations, T_guess=None, model_centre=None):
    """Initial T_model_points (K, 4, 4) for the multi-start (see the module docstring)."""
    p = np.asarray(points, np.float64)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, np.float64)
    ok = np.all(np.isfinite(p), 1) & np.isfinite(w) & (w > 0)
    if not ok.any():
        raise icp.RegistrationError("no valid points to initialise from")
    pbar = (w[ok, None] * p[ok]).sum(0) / w[ok].sum()
    G = np.eye(4) if T_guess is None else np.asarray(T_guess, np.float64)
    m = G[:3, :3] @ pbar + G[:3, 3] if model_centre is None else np.asarray(model_centre, np.float64)
    R = np.asarray(rotations, np.float64) @ G[:3, :3]
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = m - R @ pbar
    return T


def selection_cost(result, cfg):
    """rmse + gate * (1 - fitness), +inf for flagged failures; batched."""
    cost = result.rmse_mm + cfg.max_distance_mm * (1.0 - result.fitness)
    return jnp.where((result.status & icp.FAILURE_MASK) != 0, jnp.inf, cost)


def multi_start(model, points, weights=None, T_guess=None, rotations=None, model_centre=None,
                cfg=icp.ICPConfig(), hip=None):
    """Run ICP from every start (vmapped) and keep the best. Returns MultiStartResult."""
    rotations = rotation_set() if rotations is None else rotations
    dtype = jnp.asarray(points).dtype
    T0 = jnp.asarray(initial_poses(points, weights, rotations, T_guess, model_centre), dtype)
    allr = icp.icp_batch(model, jnp.asarray(points), None if weights is None else jnp.asarray(weights, dtype), T0,
                       prior=hip, cfg=cfg)
    scores = selection_cost(allr, cfg)
    k = jnp.argmin(scores)
    best = jax.tree_util.tree_map(lambda a: a[k], allr)
    return MultiStartResult(best=best, index=k, all=allr, scores=scores)


def fpfh_ransac(points, model_vertices, model_normals=None, voxel_mm=3.0, max_distance_mm=None, seed=0,
                max_iteration=100000, confidence=0.999):
    """Global registration with Open3D FPFH features + RANSAC: a rough T_model_points (4, 4) float64.

    Optional alternative to multi_start; refine its result with icp. Returns (T, fitness).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    dist = 1.5 * voxel_mm if max_distance_mm is None else max_distance_mm

    def prep(xyz, normals=None):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
        pc = pc.voxel_down_sample(voxel_mm)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_mm, max_nn=30))
        feat = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_mm, max_nn=100))
        return pc, feat

    p = np.asarray(points, np.float64)
    src, fs = prep(p[np.all(np.isfinite(p), 1)])
    tgt, ft = prep(model_vertices)
    res = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, dist, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(max_iteration, confidence))
    return np.asarray(res.transformation), float(res.fitness)
