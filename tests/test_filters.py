import numpy as np
import pytest

from mreg.geometry import se3, se3_np
from mreg.tracking import filters

KCFG = filters.KalmanConfig(accel_mm_s2=20.0, accel_deg_s2=4.0, init_speed_mm_s=200.0, init_speed_deg_s=60.0,
                       meas_cov_scale=1.0, meas_floor_mm=0.3, meas_floor_deg=0.3)


def _random_twists(rng, n, scale_v=50.0, max_angle=3.0):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return np.concatenate([rng.normal(0, scale_v, (n, 3)), axes * rng.uniform(0, max_angle, (n, 1))], 1)


def test_se3_np_matches_jax_and_round_trips():
    rng = np.random.default_rng(0)
    xi = _random_twists(rng, 50)
    xi[:5, 3:] *= 1e-5  # near the identity
    T = se3_np.exp(xi)
    np.testing.assert_allclose(T, np.asarray(se3.exp(xi.astype(np.float32))), atol=2e-4 * 50)
    np.testing.assert_allclose(se3_np.log(T), xi, atol=1e-9 * 50)
    np.testing.assert_allclose(T @ se3_np.inverse(T), np.tile(np.eye(4), (50, 1, 1)), atol=1e-9)
    # the adjoint moves a twist across a transform: T exp(xi) T^-1 = exp(Ad(T) xi)
    A, B = se3_np.exp(xi[10]), se3_np.exp(0.01 * xi[11])
    np.testing.assert_allclose(A @ B @ se3_np.inverse(A), se3_np.exp(se3_np.adjoint(A) @ se3_np.log(B)), atol=1e-9)


def test_so3_log_near_pi():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for angle in (np.pi - 1e-7, np.pi - 1e-3, np.pi):
        w = se3_np.so3_log(se3_np.exp(np.r_[0, 0, 0, angle * axis])[:3, :3])
        assert abs(np.linalg.norm(w) - angle) < 1e-6
        assert abs(abs(w @ axis) - angle) < 1e-6


def test_project_to_so3_is_chordal_mean():
    R1 = se3_np.exp([0, 0, 0, 0, 0, 0.3])[:3, :3]
    R2 = se3_np.exp([0, 0, 0, 0, 0, -0.3])[:3, :3]
    np.testing.assert_allclose(se3_np.project_to_so3(0.5 * (R1 + R2)), np.eye(3), atol=1e-12)


def _screw_truth(t, xi, T0):
    return se3_np.exp(xi * t) @ T0


def test_kalman_follows_a_constant_screw_motion():
    """A femur swinging about a hip 400 mm away at 20 deg/s, measured with 0.3 mm / 0.3 deg noise at 30 Hz:
    the filter's estimate beats the measurements, and its velocity converges to the true one."""
    rng = np.random.default_rng(1)
    hip = np.array([0.0, -400.0, 500.0])
    w = np.radians([0.0, 0.0, 20.0])
    xi = np.r_[-np.cross(w, hip), w]  # rotation about an axis through the hip (spatial twist)
    T0 = se3_np.translation([0.0, 0.0, 500.0])
    centre = np.zeros(3)
    dt = 1.0 / 30.0
    state, errs_f, errs_m = None, [], []
    for k in range(150):
        t = k * dt
        T_true = _screw_truth(t, xi, T0)
        noise = np.r_[rng.normal(0, 0.3, 3), np.radians(rng.normal(0, 0.3, 3))]
        T_meas = se3_np.translation(T_true[:3, 3]) @ se3_np.exp(noise) @ se3_np.translation(-T_true[:3, 3]) @ T_true
        R = filters.measurement_cov(T_meas, np.zeros((6, 6)), centre, KCFG)  # the floor, about the moving femur
        if state is None:
            state = filters.kalman_init(T_meas, R, t, centre, KCFG)
        else:
            state = filters.kalman_predict(state, t, KCFG)
            state, nis = filters.kalman_update(state, T_meas, R)
        if k > 50:
            errs_f.append(np.linalg.norm(state.T[:3, 3] - T_true[:3, 3]))
            errs_m.append(np.linalg.norm(T_meas[:3, 3] - T_true[:3, 3]))
    assert np.mean(errs_f) < 0.75 * np.mean(errs_m)
    np.testing.assert_allclose(state.xi[3:], w, atol=np.radians(3.0))
    # the prediction one frame ahead lands near the truth there
    T_next = filters.predicted_pose(state, 150 * dt)
    assert np.linalg.norm(T_next[:3, 3] - _screw_truth(150 * dt, xi, T0)[:3, 3]) < 1.0


def test_kalman_nis_flags_a_jump():
    T0 = se3_np.translation([0.0, 0.0, 500.0])
    R = filters.measurement_cov(T0, np.zeros((6, 6)), np.zeros(3), KCFG)
    state = filters.kalman_init(T0, R, 0.0, np.zeros(3), KCFG)
    for k in range(1, 10):
        state = filters.kalman_predict(state, k / 30, KCFG)
        state, nis_still = filters.kalman_update(state, T0, R)
    state = filters.kalman_predict(state, 10 / 30, KCFG)
    _, _, nis_jump = filters.innovation(state, se3_np.translation([50.0, 0, 0]) @ T0, R)
    assert nis_still < 1.0 and nis_jump > 100.0


def test_moving_average():
    st = filters.moving_average_init()
    poses = [se3_np.exp([k, 0, 0, 0, 0, 0.1 * k]) for k in range(5)]
    for T in poses:
        st, mean = filters.moving_average_update(st, T, 3)
    assert len(st.poses) == 3
    np.testing.assert_allclose(mean[:3, 3], np.mean([P[:3, 3] for P in poses[2:]], 0))
    np.testing.assert_allclose(se3_np.so3_log(mean[:3, :3]), [0, 0, 0.3], atol=1e-3)


def test_unknown_filter():
    with pytest.raises(filters.FilterError, match="known: none, moving_average, kalman"):
        filters.check_filter("median")
