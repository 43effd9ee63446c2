"""Capture motions: the static camera protocol and the hand-held leg motion (paper stages 1 and 2).

NumPy float64 on plain arrays. ``T_world_cam`` poses follow the camera convention
(x right, y down, z forward); the femur moves rigidly about the hip ball joint.
See data_specs/tracker_and_motion.md.
"""

from __future__ import annotations

import numpy as np

from mreg.geometry.se3_np import interpolate, look_at, so3_exp


class MotionError(ValueError):
    """Bad motion/protocol parameters, or a time outside a trajectory."""


def _direction(v, what="vector"):
    """The unit vector along v (3,), or MotionError naming ``what`` when v is zero or not finite."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise MotionError(f"{what} must be a finite non-zero 3-vector, got {v}")
    return v / n


def _vec3(v, what):
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise MotionError(f"{what} must be a finite (3,) array in mm, got {v!r}")
    return v


def _perpendicular(d):
    """A deterministic unit vector perpendicular to unit d (the world axis least aligned with d)."""
    e = np.eye(3)[int(np.argmin(np.abs(d)))]
    return _direction(e - (e @ d) * d)


def sample_cap(direction, cone_rad, rng):
    """A unit vector uniformly distributed on the spherical cap of half-angle cone_rad about direction."""
    d = _direction(direction, "direction")
    u = _perpendicular(d)
    v = np.cross(d, u)
    cos_t = rng.uniform(np.cos(cone_rad), 1.0)
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = rng.uniform(0.0, 2.0 * np.pi)
    return cos_t * d + sin_t * (np.cos(phi) * u + np.sin(phi) * v)


def static_protocol(
    n_poses,
    frames_per_pose,
    target_world,
    *,
    rng,
    distance_range_mm=(300.0, 700.0),
    cone_deg=40.0,
    up_world=(0.0, 0.0, 1.0),
    view_dir_world=None,
    image_up_world=None,
    roll_range_deg=(-30.0, 30.0),
    aim_jitter_mm=10.0,
    fps=30.0,
    move_time_s=3.0,
    view="centred",
    K=None,
    image_size=None,
    view_fraction=0.6,
    view_rng=None,
    view_distance_power=0.0,
):
    """Stage 1: the camera at ``n_poses`` fixed positions around the knee, ``frames_per_pose`` frames each.

    Each pose: distance uniform in distance_range_mm from the aim point, direction from the
    target uniform on the spherical cap of half-angle cone_deg about ``view_dir_world``
    (default ``up_world``: above the supine knee; pass anterior tilted superiorly for an
    antero-superior view), aim point = target + uniform offset in a ball of radius
    aim_jitter_mm, image up = ``image_up_world`` (default: a fixed direction perpendicular to
    the nominal view) rotated by a roll uniform in roll_range_deg. The pose is identical for
    all frames of a pose (per-frame sensor noise is the renderer's job).

    ``view="offset"``: the camera, placed as above, is then turned about its centre so that the
    target lands at a pixel uniform in the central ``view_fraction`` of the width and height of
    an image of ``image_size`` (W, H) pixels with intrinsics ``K`` (drawn from ``view_rng``,
    default ``rng``, after the pose's other draws); the aim jitter is drawn but not applied
    (the target is exactly at that pixel, key ``target_rc``), and the distance has the density
    ``d ** view_distance_power`` on distance_range_mm (0: uniform; 2: uniform over the volume of
    the spherical shell), from the same uniform draw. ``"centred"``: as before.

    Returns a list of n_poses * frames_per_pose dicts with T_world_cam (4, 4), timestamp_s,
    camera_pose_id, frame_in_pose, distance_mm, aim_world (3,) (and target_rc (2,) for
    "offset"). Timestamps run at ``fps`` within a pose, with ``move_time_s`` between poses.
    """
    if not (isinstance(n_poses, (int, np.integer)) and n_poses >= 1):
        raise MotionError(f"n_poses must be a positive int, got {n_poses!r}")
    if not (isinstance(frames_per_pose, (int, np.integer)) and frames_per_pose >= 1):
        raise MotionError(f"frames_per_pose must be a positive int, got {frames_per_pose!r}")
    lo, hi = distance_range_mm
    if not 0 < lo <= hi:
        raise MotionError(f"distance_range_mm must be (near, far) with 0 < near <= far, got {distance_range_mm}")
    if not 0 <= cone_deg < 80:
        raise MotionError(f"cone_deg must be in [0, 80), got {cone_deg}")
    if not fps > 0 or move_time_s < 0:
        raise MotionError(f"fps must be > 0 and move_time_s >= 0, got {fps}, {move_time_s}")
    if aim_jitter_mm < 0 or aim_jitter_mm >= lo:
        raise MotionError(f"aim_jitter_mm must be in [0, {lo}) mm, got {aim_jitter_mm}")
    if view not in ("centred", "offset"):
        raise MotionError(f"view must be 'centred' or 'offset', got {view!r}")
    if view == "offset" and (K is None or image_size is None):
        raise MotionError("view='offset' needs the camera's K and image_size (W, H)")
    if not 0.0 <= view_fraction <= 1.0:
        raise MotionError(f"view_fraction must lie in [0, 1], got {view_fraction}")
    if not -1.0 < view_distance_power <= 8.0:
        raise MotionError(f"view_distance_power must lie in (-1, 8], got {view_distance_power}")
    target = _vec3(target_world, "target_world")
    nominal = _direction(up_world if view_dir_world is None else view_dir_world, "view_dir_world")
    if image_up_world is None:
        img_up = _perpendicular(nominal)
    else:
        img_up = _direction(image_up_world, "image_up_world")
        img_up = img_up - (img_up @ nominal) * nominal
        img_up = _direction(img_up, "image_up_world (it is parallel to the view direction)")
    frames = []
    t0 = 0.0
    for p in range(int(n_poses)):
        direction = sample_cap(nominal, np.radians(cone_deg), rng)
        dist = rng.uniform(lo, hi)
        if view == "offset" and view_distance_power != 0.0:
            q = float(view_distance_power) + 1.0  # inverse CDF of the density d**power on [lo, hi]
            dist = (lo**q + (dist - lo) / max(hi - lo, 1e-300) * (hi**q - lo**q)) ** (1.0 / q) if hi > lo else lo
        jitter = np.zeros(3)
        if aim_jitter_mm > 0:
            jitter = sample_cap(rng.standard_normal(3), np.pi, rng) * aim_jitter_mm * rng.uniform() ** (1 / 3)
        aim = target + jitter
        roll = np.radians(rng.uniform(*roll_range_deg))
        extra = {}
        if view == "offset":
            from mreg.sim.view import aim_target_at_pixel, sample_target_px

            aim = target
            target_rc = sample_target_px(rng if view_rng is None else view_rng, image_size, view_fraction)
            T = aim_target_at_pixel(look_at(aim + dist * direction, aim, img_up, roll), target, K, target_rc)
            extra = {"target_rc": target_rc}
        else:
            T = look_at(aim + dist * direction, aim, img_up, roll)
        for f in range(int(frames_per_pose)):
            frames.append({
                "T_world_cam": T.copy(),
                "timestamp_s": t0 + f / fps,
                "camera_pose_id": p,
                "frame_in_pose": f,
                "distance_mm": float(dist),
                "aim_world": aim.copy(),
                **{k: v.copy() for k, v in extra.items()},
            })
        t0 += frames_per_pose / fps + move_time_s
    return frames


# ----------------------------------------------------------------------------- stage 2: the hand-held leg


def _random_signal(rng, n_components, freq_range_hz, weight_exponent):
    """Parameters (freqs, amps, phases) of a sum of sinusoids with sum |amps| = 1 (so |s| <= 1)."""
    f = np.exp(rng.uniform(np.log(freq_range_hz[0]), np.log(freq_range_hz[1]), n_components))
    a = f**-weight_exponent * rng.uniform(0.5, 1.0, n_components)
    return f, a / a.sum(), rng.uniform(0.0, 2.0 * np.pi, n_components)


def _eval_signal(params, t):
    f, a, ph = params
    return np.sin(2.0 * np.pi * np.asarray(t)[..., None] * f + ph) @ a


def _eval_signal_accel_bound(params):
    f, a, _ = params
    return float(np.sum(a * (2.0 * np.pi * f) ** 2))


class _LegMotion:
    """Analytic leg motion: rotation vector w(t) about the hip, evaluated at any time."""

    def __init__(self, hip, T0, axes, amps_rad, params, flex_params, flex_range, time_scale):
        self.hip, self.T0, self.axes, self.amps = hip, T0, axes, amps_rad
        self.params, self.flex_params, self.flex_range, self.time_scale = params, flex_params, flex_range, time_scale

    def rotvec(self, t):
        tau = np.asarray(t, dtype=np.float64) * self.time_scale
        coeff = np.stack([0.5 * (_eval_signal(p, tau) - _eval_signal(p, 0.0)) for p in self.params], -1)
        return (coeff * self.amps) @ self.axes.T  # (..., 3), world frame

    def poses(self, t):
        R = so3_exp(self.rotvec(t))
        T = np.broadcast_to(np.eye(4), R.shape[:-2] + (4, 4)).copy()
        T[..., :3, :3] = R @ self.T0[:3, :3]
        T[..., :3, 3] = self.hip + (R @ (self.T0[:3, 3] - self.hip)[:, None])[..., 0]
        return T

    def flexion_deg(self, t):
        lo, hi = self.flex_range
        s = _eval_signal(self.flex_params, np.asarray(t, dtype=np.float64) * self.time_scale)
        return 0.5 * (lo + hi) + 0.5 * (hi - lo) * s


def _check_hand_held_inputs(hip_centre_world, T_world_femur0, distal_centre_femur, duration_s, fps,
                            frequency_range_hz, amplitude_deg, flexion_range_deg):
    """(hip_mm (3,), T_world_femur0 (4, 4), distal_centre_femur_mm (3,)) as float64, or MotionError on a bad argument."""
    hip = _vec3(hip_centre_world, "hip_centre_world")
    T0 = np.asarray(T_world_femur0, dtype=np.float64)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise MotionError(f"T_world_femur0 must be a finite (4, 4) pose, got shape {T0.shape}")
    distal_f = _vec3(distal_centre_femur, "distal_centre_femur")
    if not (duration_s > 0 and fps > 0):
        raise MotionError(f"duration_s and fps must be > 0, got {duration_s}, {fps}")
    if not 0 < frequency_range_hz[0] <= frequency_range_hz[1] < fps / 2:
        raise MotionError(f"frequency_range_hz must be 0 < lo <= hi < fps/2, got {frequency_range_hz}")
    if len(amplitude_deg) != 3 or any(a < 0 for a in amplitude_deg):
        raise MotionError(f"amplitude_deg must be three non-negative angles, got {amplitude_deg}")
    if not flexion_range_deg[0] <= flexion_range_deg[1]:
        raise MotionError(f"flexion_range_deg must be (low, high), got {flexion_range_deg}")
    return hip, T0, distal_f


def _swing_axes_world(leg_mm, axes_world):
    """(3, 3) unit rotation axes as columns: ``axes_world`` normalised, or by default two swings and the twist of ``leg_mm`` (3,)."""
    if axes_world is None:
        m = _direction(leg_mm)
        e1 = _perpendicular(m)
        return np.stack([e1, np.cross(m, e1), m], 1)
    axes = np.asarray(axes_world, dtype=np.float64)
    if axes.shape != (3, 3):
        raise MotionError(f"axes_world must be (3, 3) with unit axes as columns, got {axes.shape}")
    return axes / np.linalg.norm(axes, axis=0, keepdims=True)


def _peak_normalised_amplitudes_rad(params, amplitude_deg, t_fine_s):
    """(3,) per-axis amplitudes (rad) that make each signal's peak excursion over ``t_fine_s`` exactly amplitude_deg."""
    peaks = [np.max(np.abs(0.5 * (_eval_signal(p, t_fine_s) - _eval_signal(p, 0.0)))) for p in params]
    return np.radians(np.asarray(amplitude_deg, dtype=np.float64)) / np.maximum(peaks, 1e-12)


def _scaled_motion(base, amplitude_scale, time_scale):
    """``base`` (_LegMotion) with its rotation amplitudes times amplitude_scale and the time scale ``time_scale``."""
    return _LegMotion(base.hip, base.T0, base.axes, base.amps * amplitude_scale, base.params, base.flex_params,
                      base.flex_range, time_scale)


def _distal_centres_world_mm(motion, t_s, distal_centre_femur_mm):
    """(..., 3) world positions (mm) of the distal femur centre under ``motion`` at times t_s."""
    P = motion.poses(t_s)
    return P[..., :3, :3] @ distal_centre_femur_mm + P[..., :3, 3]


def _reach_mm(amplitude_scale, base, distal_centre_femur_mm, distal0_world_mm, t_fine_s):
    """Largest distance (mm) over t_fine_s of the distal centre from its start, amplitudes times amplitude_scale."""
    d = _distal_centres_world_mm(_scaled_motion(base, amplitude_scale, 1.0), t_fine_s, distal_centre_femur_mm)
    return np.max(np.linalg.norm(d - distal0_world_mm, axis=1))


def _workspace_amplitude_scale(base, distal_centre_femur_mm, distal0_world_mm, t_fine_s, workspace_radius_mm):
    """Amplitude scale in [0, 1] (bisection, 40 steps) keeping the distal centre within workspace_radius_mm of its start."""
    if workspace_radius_mm is None:
        return 1.0
    reach = (base, distal_centre_femur_mm, distal0_world_mm, t_fine_s)
    if _reach_mm(1.0, *reach) <= workspace_radius_mm:
        return 1.0
    lo_s, hi_s = 0.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo_s + hi_s)
        lo_s, hi_s = (mid, hi_s) if _reach_mm(mid, *reach) <= workspace_radius_mm else (lo_s, mid)
    return lo_s


def _speed_time_scale(motion, distal_centre_femur_mm, t_fine_s, max_speed_mm_s):
    """Time scale (<= 1) that caps the distal centre's peak speed under ``motion`` at 0.98 max_speed_mm_s (1 when below it)."""
    if max_speed_mm_s is None:
        return 1.0
    d = _distal_centres_world_mm(motion, t_fine_s, distal_centre_femur_mm)
    peak_mm_s = np.max(np.linalg.norm(np.diff(d, axis=0), axis=1)) / (t_fine_s[1] - t_fine_s[0])
    if peak_mm_s > max_speed_mm_s:
        return 0.98 * max_speed_mm_s / peak_mm_s
    return 1.0


def _angular_accel_bound_rad_s2(amps_rad, params, time_scale):
    """Upper bound (rad/s^2) of the rotation vector's acceleration: per axis 0.5 amp sum a (2 pi f)^2, time-scaled."""
    return float(time_scale**2 * np.linalg.norm(
        [0.5 * a * _eval_signal_accel_bound(p) for a, p in zip(amps_rad, params)]))


def hand_held_motion(
    hip_centre_world,
    T_world_femur0,
    *,
    distal_centre_femur,
    duration_s=45.0,
    fps=30.0,
    amplitude_deg=(15.0, 12.0, 8.0),
    axes_world=None,
    frequency_range_hz=(0.05, 1.0),
    n_components=5,
    flexion_range_deg=(60.0, 100.0),
    flexion_frequency_range_hz=(0.02, 0.2),
    workspace_radius_mm=150.0,
    max_speed_mm_s=200.0,
    tracker_time_offset_s=0.0,
    seed=0,
):
    """Stage 2: the leg moved by hand about the hip ball joint for ``duration_s`` seconds.

    hip_centre_world (3,): the hip (femoral head) centre in the world, mm; it stays fixed.
    T_world_femur0 (4, 4): femur pose at t = 0 (the motion starts there).
    distal_centre_femur (3,): distal femur centre, femur frame (workspace and speed checks).
    amplitude_deg: peak rotation over the run about each of ``axes_world`` (before the workspace
        and speed limits act; 3, 3 columns; default:
        two axes perpendicular to the hip->knee line, then the hip->knee line itself, i.e.
        two swings and the axial twist). Each component is a sum of ``n_components`` random
        sinusoids with frequencies log-uniform in frequency_range_hz (band-limited, smooth).
    flexion_range_deg: the knee flexion (for placing tibia/patella) moves smoothly in this range.
    workspace_radius_mm: the distal centre stays within this distance of its start (the
        rotation amplitudes are scaled down until it does). max_speed_mm_s: the distal centre's
        peak speed is capped by slowing the motion down (time scaling).
    tracker_time_offset_s: the tracker's readings are taken at t + offset (unsynchronised clocks).

    Returns dict: timestamps_s (T,), T_world_femur (T, 4, 4), flexion_deg (T,), rotvec_world
    (T, 3), distal_centre_world (T, 3), hip_centre_world (3,), tracker_timestamps_s (T,),
    T_world_femur_tracker (T, 4, 4) (poses at t + offset, exact), tracker_time_offset_s, fps,
    time_scale, angular_accel_bound_rad_s2, signal_params and leg_motion (the analytic motion:
    ``poses(t)`` and ``flexion_deg(t)`` at any time, e.g. a row's exposure time).
    """
    hip, T0, distal_f = _check_hand_held_inputs(hip_centre_world, T_world_femur0, distal_centre_femur, duration_s, fps,
                                                frequency_range_hz, amplitude_deg, flexion_range_deg)
    distal0 = T0[:3, :3] @ distal_f + T0[:3, 3]
    leg = distal0 - hip
    if np.linalg.norm(leg) < 50.0:
        raise MotionError(f"distal centre is {np.linalg.norm(leg):.1f} mm from the hip centre: check the frames")
    axes = _swing_axes_world(leg, axes_world)
    rng = np.random.default_rng(seed)
    params = [_random_signal(rng, n_components, frequency_range_hz, 0.5) for _ in range(3)]
    flex_params = _random_signal(rng, 3, flexion_frequency_range_hz, 0.5)
    n = int(round(duration_s * fps))
    t = np.arange(n) / fps
    t_fine = np.linspace(0.0, duration_s, 8 * n + 1)
    amps = _peak_normalised_amplitudes_rad(params, amplitude_deg, t_fine)
    base = _LegMotion(hip, T0, axes, amps, params, flex_params, flexion_range_deg, 1.0)
    scale = _workspace_amplitude_scale(base, distal_f, distal0, t_fine, workspace_radius_mm)
    time_scale = _speed_time_scale(_scaled_motion(base, scale, 1.0), distal_f, t_fine, max_speed_mm_s)
    motion = _scaled_motion(base, scale, time_scale)
    T = motion.poses(t)
    t_tr = t + tracker_time_offset_s
    accel_bound = _angular_accel_bound_rad_s2(amps * scale, params, time_scale)
    return {
        "timestamps_s": t,
        "T_world_femur": T,
        "flexion_deg": motion.flexion_deg(t),
        "rotvec_world": motion.rotvec(t),
        "distal_centre_world": T[:, :3, :3] @ distal_f + T[:, :3, 3],
        "hip_centre_world": hip.copy(),
        "tracker_time_offset_s": float(tracker_time_offset_s),
        "tracker_timestamps_s": t_tr,
        "T_world_femur_tracker": motion.poses(t_tr),
        "fps": float(fps),
        "time_scale": float(time_scale),
        "amplitude_scale": float(scale),
        "angular_accel_bound_rad_s2": accel_bound,
        "signal_params": {"rotation": params, "flexion": flex_params, "axes_world": axes},
        "leg_motion": motion,
    }


class StillCameraLegPoses:
    """``pose_at(t) -> (T_world_cam, T_world_femur, flexion_deg)`` of the hand-held protocol: a still camera, the moving leg.

    ``leg_motion`` is ``hand_held_motion(...)["leg_motion"]``; any time t (s) is valid. With
    ``trajectory`` (that call's dict) a frame time returns the trajectory's own samples (the same
    floats as its arrays; between them the analytic motion agrees to rounding).
    """

    def __init__(self, leg_motion, T_world_cam, trajectory=None):
        self.leg_motion = leg_motion
        self.T_world_cam = np.array(T_world_cam, np.float64)
        self._samples = None if trajectory is None else (np.asarray(trajectory["timestamps_s"], np.float64),
                                                         np.asarray(trajectory["T_world_femur"], np.float64),
                                                         np.asarray(trajectory["flexion_deg"], np.float64))

    def __call__(self, t):
        t = np.float64(t)
        if self._samples is not None:
            ts, T, flex = self._samples
            i = int(np.searchsorted(ts, t))
            if i < len(ts) and ts[i] == t:
                return self.T_world_cam, T[i], float(flex[i])
        return self.T_world_cam, self.leg_motion.poses(t), float(self.leg_motion.flexion_deg(t))


def lift_about_hip(hip_centre, axis, angle_deg):
    """(4, 4) rotation by ``angle_deg`` about the line through ``hip_centre`` along ``axis`` (the leg lifted off the table)."""
    hip = _vec3(hip_centre, "hip_centre")
    R = so3_exp(_direction(axis, "axis") * np.radians(float(angle_deg)))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, hip - R @ hip
    return T



def trajectory_poses_at(trajectory, t, key="T_world_femur", atol_s=1e-9):
    """Poses (or scalars) of a sampled trajectory at times t, by geodesic SE(3) interpolation.

    ``trajectory`` holds strictly increasing ``timestamps_s`` (T,) and ``trajectory[key]``,
    (T, 4, 4) poses (interpolated with ``mreg.geometry.se3_np.interpolate``, which
    keeps a point that all samples share, such as the hip centre, fixed) or (T,) scalars
    (linear). ``t`` scalar or (M,). Times outside the samples raise MotionError.
    """
    ts = np.asarray(trajectory["timestamps_s"], dtype=np.float64)
    vals = np.asarray(trajectory[key], dtype=np.float64)
    if len(ts) < 2 or np.any(np.diff(ts) <= 0) or len(vals) != len(ts):
        raise MotionError("trajectory needs >= 2 strictly increasing timestamps_s matching its values")
    tq = np.asarray(t, dtype=np.float64)
    scalar = tq.ndim == 0
    tq = np.atleast_1d(tq)
    if np.any(tq < ts[0] - atol_s) or np.any(tq > ts[-1] + atol_s):
        raise MotionError(f"times {tq.min():.4f}..{tq.max():.4f} s are outside the trajectory {ts[0]:.4f}..{ts[-1]:.4f} s")
    i = np.clip(np.searchsorted(ts, tq, side="right") - 1, 0, len(ts) - 2)
    alpha = np.clip((tq - ts[i]) / (ts[i + 1] - ts[i]), 0.0, 1.0)
    if vals.ndim == 1:
        out = vals[i] + alpha * (vals[i + 1] - vals[i])
    else:
        out = interpolate(vals[i], vals[i + 1], alpha)
        out[alpha == 0.0] = vals[i][alpha == 0.0]
        out[alpha == 1.0] = vals[i + 1][alpha == 1.0]
    return out[0] if scalar else out
