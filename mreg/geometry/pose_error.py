"""Pose errors of an estimated femur pose in the femur's anatomical frame (the paper's Table 4).

All in NumPy float64, batched over leading axes. Conventions (data_specs/anatomy.md):

- ``translation_mm``: distance between where the estimate and the truth put the distal femur
  centre (the anat origin), ``|T_est @ o - T_gt @ o|``.
- ``rotation_deg``: angle of the single screw-axis rotation ``R_gt^T R_est``.
- The relative rotation expressed in the anatomical frame, ``R = A^T R_gt^T R_est A`` (A the
  rotation of ``T_femur_anat``; its columns are the estimate's anat axes seen from the true
  anat frame), is decomposed as the Cardan sequence ``R = Rx(a) Ry(b) Rz(c)``: ``a`` about the
  ML axis x (subject's right) first, ``b`` about the floating AP axis, ``c`` about the
  estimate's long axis z.
- ``sagittal_deg = a``: flexion + (the proximal end tilts posteriorly, the distal end
  anteriorly, as in hip flexion) / extension -.
- ``coronal_deg = -s b`` (s = +1 right, -1 left): varus + (the distal end is displaced
  laterally relative to the proximal end: the femur abducted, a distal cut perpendicular to
  the estimated axis takes more bone medially) / valgus -.
- ``transverse_deg = -s c``: retroversion + (the estimate is externally rotated about its long
  axis: its anterior surface turned laterally, the femoral version measured from it smaller) /
  anteversion - (internal rotation).

Mirroring a right-knee error across the sagittal plane gives the left-knee error with the same
numbers, so "varus" means varus on either side.
"""

from __future__ import annotations

import numpy as np

from mreg.geometry.se3_np import as_pose


class PoseErrorError(ValueError):
    """Bad input to the pose-error metrics (shapes, side, frame)."""


ERROR_KEYS = ("translation_mm", "rotation_deg", "coronal_deg", "sagittal_deg", "transverse_deg")


def _anat_transform(femur_frame_or_T_femur_anat, side):
    obj = femur_frame_or_T_femur_anat
    frame_side = getattr(obj, "side", None)
    T = np.asarray(getattr(obj, "T_femur_anat", obj), dtype=np.float64)
    if T.shape != (4, 4):
        raise PoseErrorError(f"need a FemurFrame or a 4x4 T_femur_anat, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise PoseErrorError("T_femur_anat's rotation is not a proper rotation (orthonormal, det +1)")
    if side is None:
        side = frame_side or "right"
    if side not in ("right", "left"):
        raise PoseErrorError(f"side must be 'right' or 'left', got {side!r}")
    if frame_side is not None and frame_side != side:
        raise PoseErrorError(f"side={side!r} but the femur frame is of a {frame_side} femur")
    return T, side


def _check_poses(T, name):
    return as_pose(T, name, PoseErrorError)


def cardan_xyz(R):
    """Angles (a, b, c) in rad with R = Rx(a) Ry(b) Rz(c) (intrinsic x, y', z''), R (..., 3, 3).

    b in [-pi/2, pi/2]; at gimbal lock (|b| = pi/2) c is set to 0.
    """
    R = np.asarray(R, dtype=np.float64)
    b = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    lock = np.abs(R[..., 0, 2]) > 1 - 1e-12
    a = np.where(lock, np.arctan2(R[..., 2, 1], R[..., 1, 1]), np.arctan2(-R[..., 1, 2], R[..., 2, 2]))
    c = np.where(lock, 0.0, np.arctan2(-R[..., 0, 1], R[..., 0, 0]))
    return a, b, c


def pose_errors(T_est_cam_femur, T_gt_cam_femur, femur_frame_or_T_femur_anat, side=None):
    """Pose errors of estimated femur poses against the truth (Table 4 metrics).

    T_est_cam_femur, T_gt_cam_femur: (..., 4, 4), mm, broadcast together.
    femur_frame_or_T_femur_anat: a FemurFrame (mreg.sim.femur_frame) or its (4, 4) T_femur_anat.
    side: 'right' or 'left'; None takes the FemurFrame's side ('right' for a bare matrix).
    Returns a dict of (...) float64 arrays keyed by ERROR_KEYS (see the module docstring).
    """
    T_fa, side = _anat_transform(femur_frame_or_T_femur_anat, side)
    T_est = _check_poses(T_est_cam_femur, "T_est_cam_femur")
    T_gt = _check_poses(T_gt_cam_femur, "T_gt_cam_femur")
    o = np.append(T_fa[:3, 3], 1.0)
    p_est = (T_est @ o)[..., :3]
    p_gt = (T_gt @ o)[..., :3]
    R_rel = np.swapaxes(T_gt[..., :3, :3], -1, -2) @ T_est[..., :3, :3]
    cos = np.clip((np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0; use atan2 of the axis part and the trace part
    w = np.stack([R_rel[..., 2, 1] - R_rel[..., 1, 2], R_rel[..., 0, 2] - R_rel[..., 2, 0],
                  R_rel[..., 1, 0] - R_rel[..., 0, 1]], -1)
    angle = np.arctan2(0.5 * np.linalg.norm(w, axis=-1), cos)
    A = T_fa[:3, :3]
    a, b, c = cardan_xyz(A.T @ R_rel @ A)
    s = 1.0 if side == "right" else -1.0
    return {
        "translation_mm": np.linalg.norm(p_est - p_gt, axis=-1),
        "rotation_deg": np.rad2deg(angle),
        "coronal_deg": np.rad2deg(-s * b),
        "sagittal_deg": np.rad2deg(a),
        "transverse_deg": np.rad2deg(-s * c),
    }


def summarize(values):
    """mean, sd (ddof=1), 95% CI of the mean (Student t, n-1 dof) and n of a set of values.

    NaNs are dropped. With n = 1, sd and the CI bounds are NaN; with n = 0, everything is NaN.
    """
    from scipy import stats

    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return {"mean": float("nan"), "sd": float("nan"), "ci95_low": float("nan"), "ci95_high": float("nan"), "n": 0}
    mean = float(x.mean())
    if n == 1:
        return {"mean": mean, "sd": float("nan"), "ci95_low": float("nan"), "ci95_high": float("nan"), "n": 1}
    sd = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1) * sd / np.sqrt(n))
    return {"mean": mean, "sd": sd, "ci95_low": mean - half, "ci95_high": mean + half, "n": n}


def summarize_errors(errors):
    """summarize() for each entry of a pose_errors() dict: {key: {mean, sd, ci95_low, ci95_high, n}}."""
    return {k: summarize(v) for k, v in errors.items()}
