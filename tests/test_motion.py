"""Tests of the capture motions: static camera protocol, hand-held leg motion, interpolation."""

import numpy as np
import pytest

from mreg.geometry import se3_np
from mreg.geometry.camera import intrinsics_matrix, project
from mreg.sim import motion
from mreg.sim.anatomy import load_bone


@pytest.fixture(scope="module")
def femur_points():
    V = load_bone("femur").vertices
    z = V[:, 2]
    return V[z > z.max() - 40].mean(0), V[z < z.min() + 30].mean(0)  # head centre, distal centre


@pytest.fixture(scope="module")
def leg(femur_points):
    head, distal = femur_points
    T0 = np.eye(4)
    T0[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # supine: anterior up
    T0[:3, 3] = [0.0, 0.0, 900.0]
    hip = T0[:3, :3] @ head + T0[:3, 3]
    return {"T0": T0, "hip": hip, "head": head, "distal": distal}


def test_look_at_points_the_optical_axis_at_the_target():
    T = se3_np.look_at([100.0, 50.0, 500.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    p_cam = se3_np.inverse(T)[:3, :3] @ np.zeros(3) + se3_np.inverse(T)[:3, 3]
    np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-9)
    assert p_cam[2] == pytest.approx(np.linalg.norm([100.0, 50.0, 500.0]))
    # Image up (-y_cam) leans towards the requested world direction; x right = z x up.
    assert -T[:3, 1] @ np.array([1.0, 0.0, 0.0]) > 0.9
    R90 = se3_np.look_at([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], roll_rad=np.pi / 2)
    R0 = se3_np.look_at([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(R90[:3, 2], R0[:3, 2], atol=1e-12)
    assert abs(R90[:3, 0] @ R0[:3, 0]) < 1e-12
    with pytest.raises(se3_np.GeometryError, match="parallel"):
        se3_np.look_at([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])


def test_static_protocol_geometry():
    rng = np.random.default_rng(0)
    target = np.array([10.0, -20.0, 30.0])
    n_poses, fpp, cone = 40, 5, 35.0
    frames = motion.static_protocol(n_poses, fpp, target, rng=rng, cone_deg=cone, aim_jitter_mm=0.0,
                                view_dir_world=[1.0, 0.0, 1.0], image_up_world=[1.0, 0.0, 0.0])
    assert len(frames) == n_poses * fpp
    K = intrinsics_matrix(460.0, 460.0, 319.5, 179.5)
    nominal = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    dists, angles = [], []
    for f in frames:
        T = f["T_world_cam"]
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        p = se3_np.inverse(T)[:3, :3] @ target + se3_np.inverse(T)[:3, 3]
        np.testing.assert_allclose(project(p, K), [319.5, 179.5], atol=1e-6)  # target at the image centre
        dists.append(p[2])
        angles.append(np.degrees(np.arccos(np.clip(-T[:3, 2] @ nominal, -1, 1))))
    assert 300.0 <= min(dists) and max(dists) <= 700.0
    assert max(dists) - min(dists) > 200.0  # the range is used
    assert max(angles) <= cone + 1e-9 and max(angles) > 0.5 * cone
    # Poses fixed within a pose id, different across ids; indices and timestamps consistent.
    ids = np.array([f["camera_pose_id"] for f in frames])
    np.testing.assert_array_equal(ids, np.repeat(np.arange(n_poses), fpp))
    np.testing.assert_array_equal([f["frame_in_pose"] for f in frames], np.tile(np.arange(fpp), n_poses))
    for p in range(n_poses):
        Ts = [f["T_world_cam"] for f in frames if f["camera_pose_id"] == p]
        assert all(np.array_equal(Ts[0], T) for T in Ts)
    centres = np.array([frames[p * fpp]["T_world_cam"][:3, 3] for p in range(n_poses)])
    assert np.min(np.linalg.norm(centres[1:] - centres[:-1], axis=1)) > 1.0
    ts = np.array([f["timestamp_s"] for f in frames])
    assert np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(np.diff(ts[:fpp]), 1 / 30.0)


def test_static_protocol_aim_jitter_keeps_target_near_centre():
    rng = np.random.default_rng(1)
    frames = motion.static_protocol(30, 1, np.zeros(3), rng=rng, aim_jitter_mm=15.0)
    K = intrinsics_matrix(460.0, 460.0, 319.5, 179.5)
    off = []
    for f in frames:
        T = f["T_world_cam"]
        p = se3_np.inverse(T)[:3, 3]
        uv = project(p, K)
        off.append(np.hypot(uv[0] - 319.5, uv[1] - 179.5))
        assert 300.0 - 15.0 <= np.linalg.norm(T[:3, 3]) <= 700.0 + 15.0
        assert np.linalg.norm(f["aim_world"]) <= 15.0 + 1e-9
    # Within the angle the jitter subtends at the nearest distance.
    assert max(off) <= 460.0 * np.tan(np.arcsin(15.0 / 300.0)) + 1e-6
    assert max(off) > 1.0
    # The camera looks at the knee from above it (nominal view = up).
    assert all(f["T_world_cam"][2, 3] > 0 for f in frames)


def test_static_protocol_rejects_bad_input():
    rng = np.random.default_rng(0)
    with pytest.raises(motion.MotionError):
        motion.static_protocol(0, 5, np.zeros(3), rng=rng)
    with pytest.raises(motion.MotionError, match="distance_range_mm"):
        motion.static_protocol(2, 5, np.zeros(3), rng=rng, distance_range_mm=(700, 300))
    with pytest.raises(motion.MotionError, match="target_world"):
        motion.static_protocol(2, 5, np.zeros(2), rng=rng)
    with pytest.raises(motion.MotionError, match="cone_deg"):
        motion.static_protocol(2, 5, np.zeros(3), rng=rng, cone_deg=90)


def _ang_vel_acc(T, fps):
    """World-frame angular velocity (T-1, 3) and acceleration magnitude (T-2,) by finite differences."""
    from scipy.spatial.transform import Rotation

    R = T[:, :3, :3]
    om = Rotation.from_matrix(np.einsum("tji,tjk->tik", R[:-1], R[1:])).as_rotvec() * fps
    om = np.einsum("tij,tj->ti", R[:-1], om)
    return om, np.linalg.norm(np.diff(om, axis=0), axis=1) * fps


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hand_held_motion_ball_joint_smooth_realistic(leg, seed):
    tr = motion.hand_held_motion(leg["hip"], leg["T0"], distal_centre_femur=leg["distal"], duration_s=45.0, fps=30.0,
                             seed=seed)
    T = tr["T_world_femur"]
    assert T.shape == (1350, 4, 4) and tr["timestamps_s"].shape == (1350,)
    np.testing.assert_allclose(np.diff(tr["timestamps_s"]), 1 / 30.0, atol=1e-12)
    np.testing.assert_allclose(T[0], leg["T0"], atol=1e-12)
    np.testing.assert_allclose(np.einsum("tij,tjk->tik", np.swapaxes(T[:, :3, :3], 1, 2), T[:, :3, :3]),
                               np.broadcast_to(np.eye(3), (1350, 3, 3)), atol=1e-12)
    # Ball joint: the femoral head centre does not move.
    hip_t = T[:, :3, :3] @ leg["head"] + T[:, :3, 3]
    assert np.abs(hip_t - leg["hip"]).max() < 1e-6
    # Realistic hand-held speeds of the distal femur and the workspace.
    d = tr["distal_centre_world"]
    speed = np.linalg.norm(np.diff(d, axis=0), axis=1) * 30.0
    assert 40.0 < speed.max() <= 200.0 * 1.01
    assert 10.0 < speed.mean() < 150.0
    assert np.linalg.norm(d - d[0], axis=1).max() <= 150.0 + 1e-6
    # Rotation amplitudes as requested (peak about each axis).
    coeff = np.degrees(np.abs(tr["rotvec_world"] @ tr["signal_params"]["axes_world"]).max(0))
    expect = np.array([15.0, 12.0, 8.0]) * tr["amplitude_scale"]
    assert np.all(coeff <= expect + 1e-6) and np.all(coeff > 0.8 * expect)
    # Smooth: bounded angular acceleration (band-limited signal), no jumps.
    om, acc = _ang_vel_acc(T, 30.0)
    assert acc.max() <= 1.25 * tr["angular_accel_bound_rad_s2"] + 1e-6
    assert acc.max() < 5.0 and np.linalg.norm(om, axis=1).max() < 1.0
    f = tr["flexion_deg"]
    assert 60.0 <= f.min() and f.max() <= 100.0 and f.max() - f.min() > 5.0
    assert np.abs(np.diff(f)).max() * 30.0 < 40.0  # deg/s


def test_hand_held_workspace_and_speed_limits(leg):
    tr = motion.hand_held_motion(leg["hip"], leg["T0"], distal_centre_femur=leg["distal"], duration_s=20.0,
                             workspace_radius_mm=40.0, max_speed_mm_s=30.0, seed=3)
    d = tr["distal_centre_world"]
    assert np.linalg.norm(d - d[0], axis=1).max() <= 40.0 + 1e-6
    assert np.linalg.norm(np.diff(d, axis=0), axis=1).max() * 30.0 <= 30.0 * 1.01
    assert tr["amplitude_scale"] < 1.0 and tr["time_scale"] < 1.0
    assert len(tr["timestamps_s"]) == 600


def test_hand_held_tracker_time_offset(leg):
    fps = 30.0
    kw = dict(distal_centre_femur=leg["distal"], duration_s=10.0, fps=fps, seed=4)
    base = motion.hand_held_motion(leg["hip"], leg["T0"], **kw)
    # An offset of a whole number of frames shifts the tracker trajectory by that many frames exactly.
    sh = motion.hand_held_motion(leg["hip"], leg["T0"], tracker_time_offset_s=3 / fps, **kw)
    np.testing.assert_allclose(sh["T_world_femur"], base["T_world_femur"], atol=0)
    np.testing.assert_allclose(sh["T_world_femur_tracker"][:-3], base["T_world_femur"][3:], atol=1e-9)
    np.testing.assert_allclose(sh["tracker_timestamps_s"], base["timestamps_s"] + 0.1)
    # A fractional offset agrees with interpolating the camera-clock trajectory at t + offset.
    off = 0.0437
    fr = motion.hand_held_motion(leg["hip"], leg["T0"], tracker_time_offset_s=off, **kw)
    inner = fr["tracker_timestamps_s"] <= base["timestamps_s"][-1]
    Ti = motion.trajectory_poses_at(base, fr["tracker_timestamps_s"][inner])
    di = Ti[:, :3, :3] @ leg["distal"] + Ti[:, :3, 3]
    dt = fr["T_world_femur_tracker"][inner, :3, :3] @ leg["distal"] + fr["T_world_femur_tracker"][inner, :3, 3]
    # Interpolation error at 30 fps: at most ~ max acceleration * dt^2 / 8 (mm).
    acc = np.linalg.norm(np.diff(base["distal_centre_world"], 2, axis=0), axis=1).max() * fps**2
    assert np.abs(di - dt).max() < 1.5 * acc / fps**2 / 8 + 1e-6
    # The unsynchronised reading is off by speed * offset, to within the acceleration term.
    d0 = base["distal_centre_world"][inner]
    lag = np.linalg.norm(dt - d0, axis=1)
    speed = np.linalg.norm(np.gradient(base["distal_centre_world"], axis=0), axis=1)[inner] * fps
    assert np.all(np.abs(lag - speed * off) <= 0.5 * acc * off**2 + 0.05)
    assert lag.max() > 3.0  # a 44 ms lag is millimetres at hand-held speeds


def test_trajectory_poses_at_interpolation(leg):
    tr = motion.hand_held_motion(leg["hip"], leg["T0"], distal_centre_femur=leg["distal"], duration_s=5.0, seed=5)
    ts = tr["timestamps_s"]
    np.testing.assert_allclose(motion.trajectory_poses_at(tr, ts[7]), tr["T_world_femur"][7], atol=1e-12)
    np.testing.assert_allclose(motion.trajectory_poses_at(tr, ts), tr["T_world_femur"], atol=1e-12)
    # Geodesic interpolation keeps the ball joint fixed between samples.
    tq = np.linspace(0.0, ts[-1], 333)
    Tq = motion.trajectory_poses_at(tr, tq)
    hip_q = Tq[:, :3, :3] @ leg["head"] + Tq[:, :3, 3]
    assert np.abs(hip_q - leg["hip"]).max() < 1e-6
    # Midpoint of two rotations about a common axis is the half rotation (analytic).
    T1 = np.eye(4)
    T1[:3, :3] = se3_np.so3_exp(np.array([0.0, 0.0, 0.6]))
    T1[:3, 3] = [10.0, 0.0, 0.0]
    toy = {"timestamps_s": np.array([0.0, 1.0]), "T_world_femur": np.stack([np.eye(4), T1]), "x": np.array([0.0, 2.0])}
    mid = motion.trajectory_poses_at(toy, 0.5)
    np.testing.assert_allclose(mid[:3, :3], se3_np.so3_exp(np.array([0.0, 0.0, 0.3])), atol=1e-12)
    np.testing.assert_allclose(mid @ mid, T1, atol=1e-9)  # half the screw motion, twice, is the whole
    assert motion.trajectory_poses_at(toy, 0.25, key="x") == pytest.approx(0.5)
    with pytest.raises(motion.MotionError, match="outside"):
        motion.trajectory_poses_at(tr, ts[-1] + 0.1)


def test_hand_held_rejects_bad_input(leg):
    with pytest.raises(motion.MotionError, match="hip_centre_world"):
        motion.hand_held_motion(np.zeros(2), leg["T0"], distal_centre_femur=leg["distal"])
    with pytest.raises(motion.MotionError, match="T_world_femur0"):
        motion.hand_held_motion(leg["hip"], np.eye(3), distal_centre_femur=leg["distal"])
    with pytest.raises(motion.MotionError, match="frequency_range_hz"):
        motion.hand_held_motion(leg["hip"], leg["T0"], distal_centre_femur=leg["distal"], frequency_range_hz=(0.1, 20.0))
    with pytest.raises(motion.MotionError, match="from the hip"):
        motion.hand_held_motion(leg["hip"], leg["T0"], distal_centre_femur=leg["head"])


def test_still_camera_leg_poses_evaluate_the_motion_at_any_time(leg):
    tr = motion.hand_held_motion(leg["hip"], leg["T0"], distal_centre_femur=leg["distal"], duration_s=3.0, seed=6,
                             flexion_range_deg=(20.0, 40.0))
    T_wc = se3_np.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 900.0], [1.0, 0.0, 0.0])
    pose_at = motion.StillCameraLegPoses(tr["leg_motion"], T_wc)
    for i in (0, 17, 89):
        T_c, T_f, flex = pose_at(tr["timestamps_s"][i])
        np.testing.assert_array_equal(T_c, T_wc)
        np.testing.assert_allclose(T_f, tr["T_world_femur"][i], atol=1e-12)
        assert flex == pytest.approx(tr["flexion_deg"][i])
    # between frames (a row's exposure time), and before the first frame: on the smooth motion, hip fixed
    _, T_f, flex = pose_at(-0.0123)
    assert np.abs(T_f[:3, :3] @ leg["head"] + T_f[:3, 3] - leg["hip"]).max() < 1e-6
    assert 20.0 <= flex <= 40.0


def test_lift_about_hip_raises_the_knee_and_keeps_the_hip():
    hip, knee = np.array([0.0, 0.0, 0.0]), np.array([400.0, 0.0, 0.0])
    T = motion.lift_about_hip(hip, [0.0, -1.0, 0.0], 15.0)  # about -y: +x turns towards +z
    np.testing.assert_allclose(T[:3, :3] @ hip + T[:3, 3], hip, atol=1e-12)
    lifted = T[:3, :3] @ knee + T[:3, 3]
    assert lifted[2] == pytest.approx(400.0 * np.sin(np.radians(15.0)))


def test_hand_held_protocol_flexion_varies_within_the_configured_range():
    from mreg.config import load_config
    from mreg.sim import capture
    from mreg.sim.run import protocol_frames

    cfg = load_config("mreg/configs/simulate.py", ["protocol=hand_held", "hand_held.duration_s=45.0",
                                                         "tracker.probe_points=300", "hand_held.flexion_amplitude_deg=12.0"])
    b = capture.make_bench(cfg, 0)
    specs = protocol_frames(b, cfg)
    flex = np.array([s["motion"].pose_at(s["timestamp_s"])[2] for s in specs])
    f0 = b.knee.flexion_deg
    assert f0 - 12.0 <= flex.min() and flex.max() <= f0 + 12.0
    assert flex.max() - flex.min() > 8.0  # a slow flexion-extension over the run
    assert np.abs(np.diff(flex)).max() * 30.0 < 30.0  # deg/s: slow
    # the leg starts lifted off the table, the camera looks at the lifted knee
    fr = b.knee.femur_frame
    T_wf0 = specs[0]["T_world_femur"]
    from mreg.sim.leg import leg_axes

    up = leg_axes(b.knee).up
    lift = (T_wf0[:3, :3] @ fr.distal_centre + T_wf0[:3, 3] - fr.distal_centre) @ up
    assert lift > 50.0
    cfg.hand_held.flexion_amplitude_deg = -1.0
    with pytest.raises(ValueError, match="flexion_amplitude_deg"):
        protocol_frames(b, cfg)


def test_hand_held_motion_seed_draws_another_motion_on_the_same_bench():
    from mreg.config import load_config
    from mreg.sim import capture
    from mreg.sim.run import protocol_frames

    base = ["protocol=hand_held", "hand_held.duration_s=2.0", "tracker.probe_points=300"]
    cfg = load_config("mreg/configs/simulate.py", base)
    assert cfg.hand_held.motion_seed == -1
    b = capture.make_bench(cfg, 0)

    def femur_poses(*overrides):
        return np.stack([s["T_world_femur"] for s in protocol_frames(b, load_config("mreg/configs/simulate.py",
                                                                                    base + list(overrides)))])

    default = femur_poses()
    np.testing.assert_array_equal(default, femur_poses(f"hand_held.motion_seed={int(cfg.seed)}"))  # -1: the bench's seed
    one, two = femur_poses("hand_held.motion_seed=1"), femur_poses("hand_held.motion_seed=2")
    distal = b.knee.femur_frame.distal_centre
    knee_one, knee_two = one[:, :3, :3] @ distal + one[:, :3, 3], two[:, :3, :3] @ distal + two[:, :3, 3]
    assert np.linalg.norm(knee_one - knee_two, axis=1).max() > 5.0  # another motion of the knee
    with pytest.raises(ValueError, match="motion_seed"):
        femur_poses("hand_held.motion_seed=-2")
