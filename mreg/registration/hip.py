"""Hip-centre constraint: the femoral head centre, and the hip centre estimated from tracked poses.

The prior itself is ``priors.HipPrior`` (head centre in the model frame, hip centre in the
points' frame, information matrix); this module finds its inputs:
- ``femoral_head_centre(vertices)``: sphere fit to the femoral head of the model (femur frame).
- ``estimate_hip_centre(T_cam_femur_seq, point_on_femur)``: without markers, from the
  distal-femur poses tracked while the leg is moved about the hip. "pivot": the linear
  pivot calibration R_k h_femur + t_k = h_cam for all k (uses the full poses); "sphere":
  a least-squares sphere fit to the camera-frame trajectory of ``point_on_femur``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mreg.geometry.fitting import fit_sphere
from mreg.geometry.se3_np import GeometryError
from mreg.registration.priors import HipPrior


class HipError(ValueError):
    """Too few or degenerate poses/points for a hip-centre estimate."""


class HipCentreEstimate(NamedTuple):
    """centre_cam (3,) mm; centre_femur (3,) mm (the head centre in the femur frame implied by the fit);
    covariance_cam (3, 3) mm^2; rms_mm: residual RMS; n_poses."""

    centre_cam: np.ndarray
    centre_femur: np.ndarray
    covariance_cam: np.ndarray
    rms_mm: float
    n_poses: int


def _fit_sphere(points):
    """``fit_sphere`` with 10 geometric steps; HipError when the points do not lie near a sphere."""
    try:
        c, r, rms = fit_sphere(points, geometric_steps=10)
    except GeometryError as e:
        raise HipError(str(e)) from None
    if not np.all(np.isfinite(c)) or rms > 0.5 * r:
        raise HipError("sphere fit failed: the points do not lie near a sphere (coplanar or collinear motion?)")
    return c, r, rms


def femoral_head_centre(vertices, proximal_mm=60.0, axis=2, iterations=3):
    """Centre (3,) and radius (mm) of the femoral head of a femur mesh in its own frame.

    Takes the vertices within proximal_mm of the top (+axis is superior), keeps the medial
    cluster (the head, away from the greater trochanter: the side farthest from the shaft
    axis), and fits a sphere, dropping vertices off the sphere (neck) between refits.
    """
    v = np.asarray(vertices, np.float64)
    top = v[:, axis].max()
    prox = v[v[:, axis] >= top - proximal_mm]
    shaft = v[(v[:, axis] > v[:, axis].min() + 0.4 * np.ptp(v[:, axis])) & (v[:, axis] < top - 0.4 * np.ptp(v[:, axis]))]
    axis_xy = shaft.mean(0)
    other = [i for i in range(3) if i != axis]
    off = prox[:, other] - axis_xy[other]
    # the head lies on the side of the largest lateral offset of the proximal vertices
    direction = off[np.argmax(np.linalg.norm(off, axis=1))]
    direction /= np.linalg.norm(direction)
    pts = prox[off @ direction > 0.5 * np.max(off @ direction)]
    c, r, _ = _fit_sphere(pts)
    for _ in range(iterations):
        dev = np.abs(np.linalg.norm(pts - c, axis=1) - r)
        pts = pts[dev < max(1.0, 2.0 * np.median(dev))]
        c, r, _ = _fit_sphere(pts)
    return c, r


def estimate_hip_centre(T_cam_femur_seq, point_on_femur=None, method="pivot"):
    """Hip centre in the camera frame from K >= 3 tracked poses T_cam_femur (K, 4, 4) of a leg moved about the hip.

    method "pivot" solves R_k h_f + t_k = h_c in least squares (point_on_femur unused);
    "sphere" fits a sphere to T_k @ point_on_femur (needs K >= 4). Returns HipCentreEstimate.
    """
    T = np.asarray(T_cam_femur_seq, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise HipError(f"T_cam_femur_seq must have shape (K, 4, 4), got {T.shape}")
    K = len(T)
    R, t = T[:, :3, :3], T[:, :3, 3]
    if method == "pivot":
        if K < 3:
            raise HipError(f"pivot calibration needs at least 3 poses, got {K}")
        A = np.concatenate([R, -np.broadcast_to(np.eye(3), (K, 3, 3))], 2).reshape(3 * K, 6)
        b = -t.reshape(3 * K)
        sv = np.linalg.svd(A, compute_uv=False)
        if sv[-1] < 1e-6 * sv[0]:
            raise HipError("pivot calibration is degenerate: the poses barely rotate (move the leg about the hip)")
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
        res = A @ x - b
        dof = max(3 * K - 6, 1)
        s2 = res @ res / dof
        cov = s2 * np.linalg.inv(A.T @ A)
        per_pose = np.linalg.norm(res.reshape(K, 3), axis=1)
        return HipCentreEstimate(x[3:], x[:3], cov[3:, 3:], float(np.sqrt(np.mean(per_pose ** 2))), K)
    if method == "sphere":
        if point_on_femur is None:
            raise HipError("method 'sphere' needs point_on_femur (femur frame, mm)")
        x = R @ np.asarray(point_on_femur, np.float64) + t
        c, r, rms = _fit_sphere(x)
        A = np.concatenate([2 * x, np.ones((K, 1))], 1)
        cov = (rms ** 2) * np.linalg.inv(A.T @ A / 4.0)[:3, :3] if K >= 4 else np.eye(3) * np.inf
        c_f = np.mean([np.linalg.solve(R[k], c - t[k]) for k in range(K)], 0)
        return HipCentreEstimate(c, c_f, cov, rms, K)
    raise HipError(f"method must be 'pivot' or 'sphere', got {method!r}")


def hip_prior(estimate, head_femur, sigma_mm=None, weight=1.0):
    """HipPrior for icp from a HipCentreEstimate and the model's head centre (femur frame).

    Information = weight * inv(covariance), or weight / sigma_mm^2 * I when sigma_mm is given.
    """
    import jax.numpy as jnp

    cov = np.eye(3) * sigma_mm ** 2 if sigma_mm is not None else np.asarray(estimate.covariance_cam) + 1e-6 * np.eye(3)
    info = weight * np.linalg.inv(cov)
    return HipPrior(centre_points=jnp.asarray(estimate.centre_cam, jnp.float32),
                    head_model=jnp.asarray(head_femur, jnp.float32), info=jnp.asarray(info, jnp.float32))
