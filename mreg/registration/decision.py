"""Accept or reject a registration: is the pose to be trusted?

A registration is accepted only when every test passes (each failed test adds a reason):

| test | passes when |
|---|---|
| solver | no failure bit in ``ICPResult.status`` (too few points, degenerate, outside the field, few inliers) |
| points | ``n_valid >= min_points`` |
| extent | ``radius_mm >= min_radius_mm`` (RMS distance from the centroid: a small blob is refused) |
| flatness | ``thickness_mm >= min_thickness_mm`` (the points' smallest standard deviation: a flat patch is refused) |
| residual | ``rmse_mm <= max_rms_ratio * sqrt(s^2 + model_error_mm^2)``, ``s`` the RMS over the points of the residual noise expected at each (``expected_residual_mm``) |
| inliers | ``fitness >= min_fitness`` |
| conditioning | ``condition <= max_condition`` (the scaled Gauss-Newton Hessian; a surface that lets the bone slide) |
| rotation spread | ``rot_std_deg <= max_rot_std_deg``: the largest standard deviation of the rotation in ``ICPResult.covariance`` (``sigma^2 H^-1``; a fit that leaves a turn of the bone loosely held) |
| ambiguity | when a runner-up cost is given: ``runner_up_cost_mm >= min_cost_margin * cost_mm`` (another, distant pose fits nearly as well) |
| prediction | when ``T_predicted`` is given (tracking): the pose moves ``centre_model`` by at most ``max_pred_mm`` from where the prediction puts it, and the rotation between them is at most ``max_pred_deg`` |

The expected residual noise of a point is its depth noise (the D415 model,
``mreg.sim.d415.expected_depth_noise_mm``: Intel's ``sigma_z = z^2 subpixel / (f_px baseline)``
and the depth unit's quantisation) times ``|d . n|``: a depth error ``e`` moves the point
``p = z d`` (``d = p / z``, the ray with unit z) by ``e d``, whose component along the model's
normal ``n`` (in the camera frame) is the point-to-plane residual. The thresholds are calibrated
on simulated good and bad registrations by ``experiments/decision_calibration.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from mreg.geometry import se3_np
from mreg.registration.field import lookup_nearest
from mreg.registration import icp


class DecisionConfig(NamedTuple):
    """Thresholds of decide() (static, hashable); the residual, inlier, conditioning and ambiguity
    thresholds as calibrated by experiments/decision_calibration.py (data_specs/registration.md)."""

    min_points: int = 150
    min_radius_mm: float = 15.0
    min_thickness_mm: float = 1.0
    max_rms_ratio: float = 1.4
    model_error_mm: float = 0.3
    min_fitness: float = 0.95
    max_condition: float = 150.0
    max_rot_std_deg: float = 1.0
    min_cost_margin: float = 1.2
    max_pred_mm: float = 10.0
    max_pred_deg: float = 10.0


class Decision(NamedTuple):
    """accept, the reasons for a refusal (empty when accepted), and the figures tested."""

    accept: bool
    reasons: list
    rms_mm: float
    rms_limit_mm: float
    expected_noise_mm: float
    fitness: float
    condition: float
    rot_std_deg: float
    n_valid: int
    radius_mm: float
    thickness_mm: float
    cost_mm: float
    runner_up_cost_mm: float
    pred_mm: float
    pred_deg: float

    def summary(self):
        """A JSON-ready dict."""
        return {k: (v if k == "reasons" else bool(v) if k == "accept" else float(v)) for k, v in self._asdict().items()}


@jax.jit
def _model_normals(field, points_model):
    return lookup_nearest(field, points_model)[1]


def expected_residual_mm(field, points_cam, T_model_points, depth_noise_mm=None):
    """Point-to-plane residual noise (N,) mm expected of camera-frame points (N, 3) at a pose.

    depth_noise_mm: scalar or (N,) depth RMS; default the D415's at each point's depth.
    """
    p = np.asarray(points_cam, np.float64)
    T = np.asarray(T_model_points, np.float64)
    if depth_noise_mm is None:
        from mreg.sim.d415 import expected_depth_noise_mm

        depth_noise_mm = expected_depth_noise_mm(p[:, 2])
    # one jitted lookup per point-count bucket (an eager lookup compiles each op for every new count)
    x, _ = icp.pad_points((p @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
    n = np.asarray(_model_normals(field, x))[:len(p)]
    n_cam = n.astype(np.float64) @ T[:3, :3]  # the model normals in the camera frame
    d = p / np.where(np.abs(p[:, 2:3]) > 1e-9, p[:, 2:3], 1e-9)
    return np.asarray(depth_noise_mm, np.float64) * np.abs(np.sum(d * n_cam, 1))


def rotation_std_deg(covariance):
    """Largest standard deviation (deg) of the rotation in a (6, 6) pose covariance ((v, w) ordering)."""
    C = np.asarray(covariance, np.float64)[3:, 3:]
    if not np.all(np.isfinite(C)):
        return float("inf")
    return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(0.5 * (C + C.T))[-1], 0.0))))


def pose_gap(T_a, T_b, centre):
    """(mm, deg) between two T_model_points: how far centre (model frame) lands apart, and the relative rotation."""
    D = np.asarray(T_a, np.float64) @ se3_np.inverse(np.asarray(T_b, np.float64))
    c = np.asarray(centre, np.float64)
    return float(np.linalg.norm(se3_np.transform_points(D, c) - c)), float(se3_np.rotation_angle_deg(D[:3, :3]))


def decide(icp_result, expected_noise_mm, cfg=DecisionConfig(), T_predicted=None, centre_model=None,
           runner_up_cost_mm=None, cost_mm=None):
    """Decision for an unbatched ICPResult.

    expected_noise_mm: scalar or per-point (N,) depth noise (mm) expected at the points;
    T_predicted / centre_model: a predicted T_model_points and the model point (e.g. the distal
    centre) at which the translation gate is measured (both needed for the prediction test);
    runner_up_cost_mm / cost_mm: the ranking cost of the best pose distinct from the chosen one,
    and the chosen one's (global registration).
    """
    r = icp.to_numpy(icp_result)
    s = float(np.sqrt(np.mean(np.square(np.asarray(expected_noise_mm, np.float64)))))
    limit = cfg.max_rms_ratio * float(np.hypot(s, cfg.model_error_mm))
    reasons = []
    status = int(r.status)
    if status & icp.FAILURE_MASK:
        reasons += ["solver: " + m for m in icp.status_messages(status & icp.FAILURE_MASK)]
    n_valid, radius = int(r.n_valid), float(r.radius_mm)
    rms, fit, cond = float(r.rmse_mm), float(r.fitness), float(r.condition)
    if n_valid < cfg.min_points:
        reasons.append(f"too few points: {n_valid} < {cfg.min_points}")
    if not radius >= cfg.min_radius_mm:
        reasons.append(f"points too compact: RMS radius {radius:.1f} mm < {cfg.min_radius_mm:g} mm")
    thickness = float(r.thickness_mm)
    if not thickness >= cfg.min_thickness_mm:
        reasons.append(f"points too flat: thickness {thickness:.2f} mm < {cfg.min_thickness_mm:g} mm (a plane fits the bone anywhere)")
    if not rms <= limit:
        reasons.append(f"residual too large: RMS {rms:.2f} mm > {limit:.2f} mm "
                       f"({cfg.max_rms_ratio:g} x the expected {s:.2f} mm noise with {cfg.model_error_mm:g} mm model error)")
    if not fit >= cfg.min_fitness:
        reasons.append(f"too few inliers: fitness {fit:.3f} < {cfg.min_fitness:g}")
    if not cond <= cfg.max_condition:
        reasons.append(f"ill-conditioned: condition {cond:.3g} > {cfg.max_condition:.3g} (the surface lets the pose slide)")
    rot_std = rotation_std_deg(r.covariance)
    if not rot_std <= cfg.max_rot_std_deg:
        reasons.append(f"rotation loosely held: standard deviation {rot_std:.2f} deg > {cfg.max_rot_std_deg:g} deg")
    cost = float("nan") if cost_mm is None else float(cost_mm)
    runner = float("inf") if runner_up_cost_mm is None else float(runner_up_cost_mm)
    if runner_up_cost_mm is not None and cost_mm is not None and not runner >= cfg.min_cost_margin * cost:
        reasons.append(f"ambiguous: a pose more than 5 mm / 5 deg away fits nearly as well "
                       f"(cost {runner:.2f} mm against {cost:.2f} mm)")
    pred_mm = pred_deg = float("nan")
    if T_predicted is not None:
        if centre_model is None:
            raise icp.RegistrationError("decide: T_predicted needs centre_model (where the translation is gated)")
        pred_mm, pred_deg = pose_gap(r.pose, T_predicted, centre_model)
        if not (pred_mm <= cfg.max_pred_mm and pred_deg <= cfg.max_pred_deg):
            reasons.append(f"inconsistent with the prediction: {pred_mm:.1f} mm / {pred_deg:.1f} deg away "
                           f"(gates {cfg.max_pred_mm:g} mm / {cfg.max_pred_deg:g} deg)")
    return Decision(accept=not reasons, reasons=reasons, rms_mm=rms, rms_limit_mm=limit, expected_noise_mm=s,
                    fitness=fit, condition=cond, rot_std_deg=rot_std, n_valid=n_valid, radius_mm=radius, thickness_mm=thickness, cost_mm=cost,
                    runner_up_cost_mm=runner, pred_mm=pred_mm, pred_deg=pred_deg)
