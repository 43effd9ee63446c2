"""Pose filters for the tracked femur: the paper's moving average and a constant-velocity Kalman
filter on SE(3). Pure functions over small NamedTuple states, NumPy float64.

Kalman filter (error state, left perturbations in the camera frame):

- state ``T`` = T_cam_femur (4, 4) and ``xi`` (6,) = (v mm/s, w rad/s), the femur's spatial
  velocity in the camera frame: the motion model is ``T(t + dt) = exp(xi dt) T(t)``, i.e. a
  constant screw motion seen from the camera (a femur swinging about a fixed hip with constant
  angular velocity is exactly such a motion). Twist ordering (v, w) as ``mreg.geometry.se3``.
- error ``(eps, d_xi)`` (12,) with ``T_true = exp(eps) T``, covariance ``P`` (12, 12).
- predict over dt: ``F = [[Ad(exp(xi dt)), dt I], [0, I]]``, ``P <- F P F^T + Q``; ``Q`` is white
  acceleration noise (``accel_mm_s2``, ``accel_deg_s2`` standard deviations per sqrt(s), i.e.
  ``q = sigma^2`` in ``[[q dt^3/3, q dt^2/2], [q dt^2/2, q dt]]``) defined in axes centred on
  ``centre_femur`` (the distal femur) and mapped to the camera frame with the adjoint, so that
  a rotation about the bone is not mistaken for a large translation.
- update with a registered pose ``Z`` (T_cam_femur) and its 6x6 covariance ``R`` (the ICP's,
  which is for ``T_femur_cam @ exp(delta)``, i.e. the left perturbation ``exp(-delta)`` of
  T_cam_femur: the same covariance): innovation ``y = log(Z T^-1)``, ``H = [I 0]``, Joseph form.
  The normalised innovation squared ``y^T S^-1 y`` (chi-square, 6 d.o.f.) is returned for
  gating.

Moving average (paper section III-C): the mean of the last ``n`` registered poses (translation
mean; rotation the chordal mean, the SVD projection of the mean matrix). It lags a moving bone by
(n - 1) / 2 frames.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mreg.geometry import se3_np

FILTERS = ("none", "moving_average", "kalman")


class FilterError(ValueError):
    """An unknown filter or a setting it cannot use."""


def check_filter(name):
    if name not in FILTERS:
        raise FilterError(f"unknown pose filter {name!r}; known: {', '.join(FILTERS)}")
    return name


class KalmanConfig(NamedTuple):
    """The filter's settings (values: the ``kalman`` block of mreg/configs/track.py)."""

    accel_mm_s2: float  # white-noise linear acceleration of the distal femur (sigma, mm/s^2 per sqrt(Hz))
    accel_deg_s2: float  # angular acceleration (deg/s^2 per sqrt(Hz))
    init_speed_mm_s: float  # prior sigma of the velocity when tracking starts
    init_speed_deg_s: float
    meas_cov_scale: float  # the ICP's covariance is optimistic (correlated depth noise): scaled by this
    meas_floor_mm: float  # plus a floor (sigma) in axes at the distal femur
    meas_floor_deg: float


class KalmanState(NamedTuple):
    T: np.ndarray  # (4, 4) T_cam_femur at time t
    xi: np.ndarray  # (6,) spatial velocity (mm/s, rad/s), camera frame
    P: np.ndarray  # (12, 12)
    t: float  # time of the estimate (s, camera clock)
    centre_femur: np.ndarray  # (3,) femur point the noise is centred on (mm, femur frame)


def _centred_adjoint(T, centre_femur):
    """Adjoint of the translation to the femur centre in the camera frame (local -> camera twists)."""
    return se3_np.adjoint(se3_np.translation(se3_np.transform_points(T, centre_femur)))


def _local_cov(sigma_mm, sigma_rad):
    return np.diag([sigma_mm ** 2] * 3 + [sigma_rad ** 2] * 3)


def measurement_cov(T_meas, icp_cov, centre_femur, cfg):
    """The measurement covariance used: ``meas_cov_scale`` x the ICP's + the floor (mapped to the camera)."""
    A = _centred_adjoint(T_meas, centre_femur)
    floor = A @ _local_cov(cfg.meas_floor_mm, np.radians(cfg.meas_floor_deg)) @ A.T
    cov = np.asarray(icp_cov, np.float64)
    cov = 0.5 * (cov + cov.T) if np.all(np.isfinite(cov)) else np.zeros((6, 6))
    return cfg.meas_cov_scale * cov + floor


def kalman_init(T_meas, R_meas, t, centre_femur, cfg):
    """Start at a registered pose (velocity 0 with the configured prior spread)."""
    T = np.asarray(T_meas, np.float64)
    A = _centred_adjoint(T, centre_femur)
    P = np.zeros((12, 12))
    P[:6, :6] = R_meas
    P[6:, 6:] = A @ _local_cov(cfg.init_speed_mm_s, np.radians(cfg.init_speed_deg_s)) @ A.T
    return KalmanState(T=T, xi=np.zeros(6), P=P, t=float(t), centre_femur=np.asarray(centre_femur, np.float64))


def predicted_pose(state, t):
    """T_cam_femur the motion model predicts at time t (no covariance)."""
    return se3_np.exp(state.xi * (float(t) - state.t)) @ state.T


def kalman_predict(state, t, cfg):
    """The state propagated to time t."""
    dt = float(t) - state.t
    if dt == 0.0:
        return state
    E = se3_np.exp(state.xi * dt)
    F = np.eye(12)
    F[:6, :6] = se3_np.adjoint(E)
    F[:6, 6:] = dt * np.eye(6)
    T = E @ state.T
    A = _centred_adjoint(T, state.centre_femur)
    adt = abs(dt)
    q = _local_cov(cfg.accel_mm_s2, np.radians(cfg.accel_deg_s2))
    Q_local = np.block([[q * adt ** 3 / 3.0, q * adt ** 2 / 2.0], [q * adt ** 2 / 2.0, q * adt]])
    G = np.zeros((12, 12))
    G[:6, :6] = A
    G[6:, 6:] = A
    P = F @ state.P @ F.T + G @ Q_local @ G.T
    return state._replace(T=T, P=0.5 * (P + P.T), t=float(t))


def innovation(state, T_meas, R_meas):
    """(y (6,), S (6, 6), normalised innovation squared) of a measurement at the state's time."""
    y = se3_np.log(np.asarray(T_meas, np.float64) @ se3_np.inverse(state.T))
    S = state.P[:6, :6] + R_meas
    return y, S, float(y @ np.linalg.solve(S, y))


def kalman_update(state, T_meas, R_meas):
    """Fuse a registered pose taken at the state's time. Returns (state, nis)."""
    y, S, nis = innovation(state, T_meas, R_meas)
    K = np.linalg.solve(S, state.P[:6, :]).T  # (12, 6) = P H^T S^-1
    dx = K @ y
    I_KH = np.eye(12)
    I_KH[:, :6] -= K
    P = I_KH @ state.P @ I_KH.T + K @ R_meas @ K.T
    T = se3_np.exp(dx[:6]) @ state.T
    return state._replace(T=T, xi=state.xi + dx[6:], P=0.5 * (P + P.T)), nis


class MovingAverageState(NamedTuple):
    poses: tuple  # the last n registered T_cam_femur, oldest first


def moving_average_init():
    return MovingAverageState(poses=())


def moving_average_update(state, T_meas, n):
    """Add a pose; returns (state, mean pose of the last n)."""
    poses = (state.poses + (np.asarray(T_meas, np.float64),))[-int(n):]
    P = np.stack(poses)
    T = np.eye(4)
    T[:3, :3] = se3_np.project_to_so3(P[:, :3, :3].mean(0))
    T[:3, 3] = P[:, :3, 3].mean(0)
    return MovingAverageState(poses=poses), T
