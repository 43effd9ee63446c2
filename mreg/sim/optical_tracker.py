"""Optical tracker (fusionTrack 500-like), markers, hand-eye calibration, digitising probe.

Everything here is NumPy float64 on plain arrays: points (N, 3) in mm and 4x4
poses ``T_a_b`` (maps frame-b coordinates into frame a). Frames: ``tracker``
(the optical tracker; x right, y down, z forward along its viewing direction,
like a camera), ``camMarker`` / ``femurMarker`` / ``probe`` (marker frames: origin
at the fiducials' centroid, fiducials in the x-y plane, +z the side the
fiducials face), ``cam`` (the D415) and ``femur`` (the femur mesh file in mm).

The tracker is simulated physically: each fiducial is perturbed in the tracker
frame with Gaussian noise (larger along the line of sight when
``depth_anisotropy > 1``) and the marker pose is re-fitted by Kabsch. With the
marker origin at the fiducials' centroid, the translation error of the fitted
pose is exactly the mean of the fiducial errors, so its 3-D RMS is
``fiducial_rms_mm / sqrt(K)`` for K fiducials (0.1 mm for the 4-fiducial
defaults). The paper's labelling chain (eq. 1) is
``T_cam_femurMarker_from_tracker``; see data_specs/tracker_and_motion.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.normals import point_cloud_normals
from mreg.geometry.se3_np import as_pose, axis_angle, from_rt, inverse, transform_points, unit


class TrackerError(ValueError):
    """Bad tracker, marker or probe input, or a marker outside the working volume when that is enforced."""


def _as_pose(T, name="T"):
    return as_pose(T, name, TrackerError)


def kabsch(points_src, points_dst, weights=None):
    """Least-squares rigid transform ``T_dst_src`` (4, 4) with dst ~= T @ src (Kabsch/Umeyama, no scale).

    ``points_src``, ``points_dst``: (K, 3) corresponding points, K >= 3, not collinear.
    A reflection is never returned.
    """
    P = np.asarray(points_src, dtype=np.float64)
    Q = np.asarray(points_dst, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise TrackerError(f"kabsch needs two (K, 3) arrays of equal shape, got {P.shape} and {Q.shape}")
    if len(P) < 3:
        raise TrackerError(f"kabsch needs at least 3 points, got {len(P)}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cp, cq = w @ P, w @ Q
    H = (P - cp).T @ ((Q - cq) * w[:, None])
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-300):
        raise TrackerError("kabsch: the points are collinear (or coincident); the rotation is undetermined")
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    return from_rt(R, cq - R @ cp)


# ----------------------------------------------------------------------------- markers


@dataclasses.dataclass(frozen=True, eq=False)
class Marker:
    """A rigid marker: fiducial positions (K, 3) in mm in the marker frame, 4 <= K <= 6.

    ``tip_mm`` (3,) is the probe tip in the marker frame for a probe, else None.
    """

    fiducials_mm: np.ndarray
    name: str = ""
    tip_mm: np.ndarray | None = None

    def __post_init__(self):
        f = np.asarray(self.fiducials_mm, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != 3 or not 4 <= f.shape[0] <= 6:
            raise TrackerError(f"marker {self.name!r}: fiducials must be (4..6, 3) mm, got shape {f.shape}")
        if not np.all(np.isfinite(f)):
            raise TrackerError(f"marker {self.name!r}: fiducials hold NaN or inf")
        d = np.linalg.norm(f[:, None] - f[None], axis=-1)[np.triu_indices(len(f), 1)]
        if d.min() < 10.0:
            raise TrackerError(f"marker {self.name!r}: fiducials {d.min():.1f} mm apart; need >= 10 mm")
        sv = np.linalg.svd(f - f.mean(0), compute_uv=False)
        if sv[1] < 1e-3 * sv[0]:
            raise TrackerError(f"marker {self.name!r}: fiducials are collinear")
        object.__setattr__(self, "fiducials_mm", f)
        if self.tip_mm is not None:
            t = np.asarray(self.tip_mm, dtype=np.float64)
            if t.shape != (3,) or not np.all(np.isfinite(t)):
                raise TrackerError(f"marker {self.name!r}: tip_mm must be a finite (3,) vector")
            object.__setattr__(self, "tip_mm", t)

    @property
    def n_fiducials(self):
        return len(self.fiducials_mm)


def _centred(points):
    p = np.asarray(points, dtype=np.float64)
    return p - p.mean(0)


def default_camera_marker():
    """4-fiducial planar marker for the D415 (asymmetric, 51-110 mm spacing), origin at the centroid."""
    return Marker(_centred([[0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [25.0, 50.0, 0.0], [-20.0, 75.0, 0.0]]), "camMarker")


def default_femur_marker():
    """4-fiducial planar bone marker (asymmetric, 60-109 mm spacing), distinct from the camera marker."""
    return Marker(_centred([[0.0, 0.0, 0.0], [85.0, 0.0, 0.0], [40.0, -45.0, 0.0], [70.0, 60.0, 0.0]]), "femurMarker")


def default_probe_marker():
    """4-fiducial digitising probe (54-107 mm spacing); the tip lies in the marker plane, 140 mm from the centroid along -y."""
    f = _centred([[0.0, 0.0, 0.0], [55.0, 0.0, 0.0], [5.0, 65.0, 0.0], [50.0, 95.0, 0.0]])
    return Marker(f, "probe", tip_mm=np.array([0.0, -140.0, 0.0]))


# ----------------------------------------------------------------------------- the tracker


@dataclasses.dataclass(frozen=True)
class TrackerModel:
    """fusionTrack 500-like stereo tracker.

    fiducial_rms_mm: 3-D RMS of one fiducial's localisation error (0.2 mm gives 0.1 mm RMS at
        the origin of a 4-fiducial marker; see ``for_marker_rms``).
    depth_anisotropy: std along the tracker's line of sight / std across it (stereo depth is worse).
    reference_depth_mm: if set, the noise std scales with (depth / reference_depth_mm)**2.
    depth_range_mm, half_angles_deg: working volume, a frustum in the tracker frame
        (z in depth_range_mm, |atan(x/z)| <= half_angles_deg[0], |atan(y/z)| <= half_angles_deg[1]).
    max_tilt_deg: a marker is visible only if its +z faces the tracker within this angle.
    enforce_working_volume: if True, measuring a marker that is not visible raises TrackerError.
    """

    fiducial_rms_mm: float = 0.2
    depth_anisotropy: float = 2.0
    reference_depth_mm: float | None = None
    depth_range_mm: tuple = (550.0, 2400.0)
    half_angles_deg: tuple = (35.0, 30.0)
    max_tilt_deg: float = 75.0
    enforce_working_volume: bool = False

    def __post_init__(self):
        if not (np.isfinite(self.fiducial_rms_mm) and self.fiducial_rms_mm >= 0):
            raise TrackerError(f"fiducial_rms_mm must be >= 0, got {self.fiducial_rms_mm}")
        if not self.depth_anisotropy > 0:
            raise TrackerError(f"depth_anisotropy must be > 0, got {self.depth_anisotropy}")
        lo, hi = self.depth_range_mm
        if not 0 < lo < hi:
            raise TrackerError(f"depth_range_mm must be (near, far) with 0 < near < far, got {self.depth_range_mm}")

    @classmethod
    def for_marker_rms(cls, marker_rms_mm, n_fiducials=4, **kw):
        """Model whose K-fiducial marker pose has ``marker_rms_mm`` 3-D RMS at the marker origin."""
        return cls(fiducial_rms_mm=float(marker_rms_mm) * np.sqrt(n_fiducials), **kw)

    def noise_std_mm(self):
        """(std across the line of sight, std along it), per axis, at the reference depth."""
        a = self.depth_anisotropy
        lat = self.fiducial_rms_mm / np.sqrt(2.0 + a * a)
        return lat, a * lat


def in_working_volume(points_tracker, model):
    """Bool (N,): points (N, 3) in the tracker frame inside the model's working volume."""
    p = np.asarray(points_tracker, dtype=np.float64)
    z = p[..., 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    ax, ay = np.radians(model.half_angles_deg)
    return (
        (z >= model.depth_range_mm[0])
        & (z <= model.depth_range_mm[1])
        & (np.abs(p[..., 0] / zs) <= np.tan(ax))
        & (np.abs(p[..., 1] / zs) <= np.tan(ay))
    )


def marker_visible(T_tracker_marker, marker, model):
    """True if all fiducials are in the working volume and the marker faces the tracker."""
    T = _as_pose(T_tracker_marker, "T_tracker_marker")
    f = transform_points(T, marker.fiducials_mm)
    if not np.all(in_working_volume(f, model)):
        return False
    to_tracker = -T[:3, 3] / max(np.linalg.norm(T[:3, 3]), 1e-9)
    return bool(T[:3, 2] @ to_tracker >= np.cos(np.radians(model.max_tilt_deg)))


def fiducial_noise(points_tracker, model, rng):
    """Gaussian localisation errors (N, 3) mm for fiducials at points_tracker (N, 3)."""
    p = np.asarray(points_tracker, dtype=np.float64)
    lat, dep = model.noise_std_mm()
    if model.reference_depth_mm:
        scale = (np.maximum(p[:, 2], 1e-9) / model.reference_depth_mm) ** 2
    else:
        scale = np.ones(len(p))
    e = rng.standard_normal(p.shape) * lat
    if dep != lat:
        los = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)
        along = rng.standard_normal(len(p)) * dep
        e = e - np.sum(e * los, 1, keepdims=True) * los + along[:, None] * los
    return e * scale[:, None]


def measure_marker(T_tracker_marker_true, marker, model, rng, return_visible=False):
    """Simulated tracker reading ``T_tracker_marker_measured`` (4, 4) of one marker.

    Each fiducial is moved to the tracker frame, perturbed by ``fiducial_noise`` and the
    pose re-fitted by Kabsch. With ``return_visible`` returns (T, visible). If the
    model enforces the working volume and the marker is not visible, raises TrackerError.
    """
    T = _as_pose(T_tracker_marker_true, "T_tracker_marker_true")
    if T.shape != (4, 4):
        raise TrackerError(f"measure_marker takes one pose (4, 4), got {T.shape}")
    visible = marker_visible(T, marker, model)
    if model.enforce_working_volume and not visible:
        raise TrackerError(
            f"marker {marker.name!r} at {np.round(T[:3, 3], 1).tolist()} mm (tracker frame) is outside the "
            f"working volume or faces away from the tracker"
        )
    f = transform_points(T, marker.fiducials_mm)
    if model.fiducial_rms_mm > 0:
        f = f + fiducial_noise(f, model, rng)
        T = kabsch(marker.fiducials_mm, f)
    return (T, visible) if return_visible else T


def measure_markers(T_tracker_marker_true, marker, model, rng):
    """``measure_marker`` over a stack of poses (..., 4, 4) -> (..., 4, 4)."""
    T = _as_pose(T_tracker_marker_true, "T_tracker_marker_true")
    flat = T.reshape(-1, 4, 4)
    return np.stack([measure_marker(t, marker, model, rng) for t in flat]).reshape(T.shape)


# ----------------------------------------------------------------------------- hand-eye calibration and mounts


def default_T_camMarker_cam():
    """True hand-eye transform of the D415: maps camera coordinates into the camera-marker frame.

    The marker sits on a bracket on top of the D415 body: its centroid at (15, -75, -35) mm in
    the camera frame (right of the depth origin, 75 mm above, 35 mm behind the glass), tilted so
    that its fiducials face up and backwards (+z_marker = camera (0, -0.766, -0.643), i.e. 50 deg
    from straight up, towards the back), which is where the tracker usually stands.
    """
    z = unit(np.array([0.0, -np.cos(np.radians(40.0)), -np.sin(np.radians(40.0))]))
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    T_cam_camMarker = from_rt(np.stack([x, y, z], 1), np.array([15.0, -75.0, -35.0]))
    return inverse(T_cam_camMarker)


def perturb_calibration(T, rot_err_deg, trans_err_mm, rng, return_error=False):
    """Calibrated (erroneous) transform ``T @ E``; E has exactly the requested error magnitudes.

    ``T`` (4, 4) is the true ``T_a_b`` (e.g. T_camMarker_cam). ``E`` = [R_e, t_e] (maps b -> b)
    rotates by exactly ``rot_err_deg`` about a uniformly random axis and has a uniformly random
    direction translation of norm exactly ``trans_err_mm``. Hence inv(T) @ T_cal = E. With
    ``return_error`` returns (T_cal, E).
    """
    T = _as_pose(T, "T")
    if rot_err_deg < 0 or trans_err_mm < 0:
        raise TrackerError(f"calibration errors must be >= 0, got {rot_err_deg} deg, {trans_err_mm} mm")
    axis = unit(rng.standard_normal(3))
    direction = unit(rng.standard_normal(3))
    E = from_rt(axis_angle(axis, np.radians(rot_err_deg)), direction * trans_err_mm)
    T_cal = T @ E
    return (T_cal, E) if return_error else T_cal


def femur_marker_mount(
    femur_points,
    head_centre,
    distal_centre,
    *,
    lateral_dir=(0.0, -1.0, 0.0),
    anterior_dir=(1.0, 0.0, 0.0),
    pin_height_mm=110.0,
    standoff_mm=125.0,
    standoff_anterior_deg=30.0,
    face_dir=None,
):
    """``T_femurMarker_femur`` for a bone marker pinned into the distal-lateral femoral shaft.

    femur_points (N, 3): femur surface points (e.g. mesh vertices), femur frame, mm.
    head_centre, distal_centre (3,): femoral head centre and distal femur centre, femur frame.
    lateral_dir, anterior_dir: femur-frame directions (defaults: the right femur mesh file,
        +y medial, +x anterior).
    pin_height_mm: pin site, measured from the distal centre up the mechanical axis.
    standoff_mm: marker origin distance from the pin entry point, along a direction
        ``standoff_anterior_deg`` from lateral towards anterior (anterolateral pins).
    face_dir: femur-frame direction the marker's fiducials face (+z_marker), default anterior
        (orthogonalised against the pin direction).
    Returns the 4x4 transform mapping femur coordinates into the femur-marker frame.
    """
    P = np.asarray(femur_points, dtype=np.float64)
    h, d = np.asarray(head_centre, float), np.asarray(distal_centre, float)
    axis = unit(h - d)
    lat = unit(np.asarray(lateral_dir, float) - (np.asarray(lateral_dir, float) @ axis) * axis)
    ant = unit(np.cross(axis, lat))
    if ant @ np.asarray(anterior_dir, float) < 0:
        ant = -ant
    height = (P - d) @ axis
    band = np.abs(height - pin_height_mm) < 6.0
    if band.sum() < 3:
        raise TrackerError(f"no femur surface points within 6 mm of the pin height {pin_height_mm} mm")
    pin_dir = unit(np.cos(np.radians(standoff_anterior_deg)) * lat + np.sin(np.radians(standoff_anterior_deg)) * ant)
    q = P[band]
    entry = q[np.argmax((q - d) @ pin_dir)]
    origin = entry + standoff_mm * pin_dir
    z = ant if face_dir is None else unit(np.asarray(face_dir, float))
    z = unit(z - (z @ pin_dir) * pin_dir)
    x = pin_dir
    y = np.cross(z, x)
    T_femur_femurMarker = from_rt(np.stack([x, y, z], 1), origin)
    return inverse(T_femur_femurMarker)


# ----------------------------------------------------------------------------- the chain (paper eq. 1)


def T_cam_femurMarker_from_tracker(T_tracker_camMarker, T_tracker_femurMarker, T_camMarker_cam):
    """Paper eq. (1): inv(T_camMarker_cam) @ inv(T_tracker_camMarker) @ T_tracker_femurMarker.

    All (..., 4, 4), broadcasting. Returns T_cam_femurMarker, so P_c = T @ P_f for probe points
    P_f in the femur-marker frame. Pass the *calibrated* T_camMarker_cam to reproduce the paper.
    """
    a = _as_pose(T_tracker_camMarker, "T_tracker_camMarker")
    b = _as_pose(T_tracker_femurMarker, "T_tracker_femurMarker")
    c = _as_pose(T_camMarker_cam, "T_camMarker_cam")
    return inverse(c) @ inverse(a) @ b


def T_cam_femur_from_tracker(T_tracker_camMarker, T_tracker_femurMarker, T_camMarker_cam, T_femurMarker_femur):
    """T_cam_femur = T_cam_femurMarker_from_tracker(...) @ T_femurMarker_femur, (..., 4, 4)."""
    d = _as_pose(T_femurMarker_femur, "T_femurMarker_femur")
    return T_cam_femurMarker_from_tracker(T_tracker_camMarker, T_tracker_femurMarker, T_camMarker_cam) @ d


# ----------------------------------------------------------------------------- the digitising probe


def paint_strokes(points, n_points, rng, spacing_mm=None, stroke_length=40, max_turn_deg=35.0):
    """Pick ``n_points`` indices into ``points`` (N, 3) along smooth strokes that 'paint' the surface.

    Strokes are lanes ``spacing_mm`` apart, sampled every ``spacing_mm / 2`` along their length
    (auto spacing: the lanes cover the surface's area with n_points samples). Each stroke
    starts at the point farthest from everything digitised so far (the first at random), keeps
    its heading within ``max_turn_deg`` per step, stays >= 0.6 spacing from earlier strokes and
    ends after ``stroke_length`` samples or when boxed in. Returns (indices (M,), stroke_id (M,)).
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    N = len(P)
    if n_points > N:
        raise TrackerError(f"cannot digitise {n_points} distinct points from {N} surface points")
    tree = cKDTree(P)
    nn = tree.query(P[rng.choice(N, min(N, 500), replace=False)], 2)[0][:, 1]
    if spacing_mm is None:
        # Surface area from occupied voxels of twice the sampling step.
        v = 2.0 * float(np.median(nn)) + 1e-9
        area = len(np.unique(np.floor(P / v).astype(np.int64), axis=0)) * v * v / 1.5
        spacing_mm = np.sqrt(2.0 * area / n_points)
    lane = max(float(spacing_mm), 2.0 * float(np.median(nn)))
    step = 0.5 * lane
    min_prev = np.full(N, np.inf)  # distance to samples of finished strokes
    taken = np.zeros(N, bool)
    out_idx, out_stroke = [], []
    cos_turn = np.cos(np.radians(max_turn_deg))
    stroke = 0
    cur = int(rng.integers(N))
    while len(out_idx) < n_points:
        heading, mine = None, []
        for _ in range(stroke_length):
            out_idx.append(cur)
            out_stroke.append(stroke)
            mine.append(cur)
            taken[cur] = True
            if len(out_idx) >= n_points:
                break
            cand = np.array(tree.query_ball_point(P[cur], 1.5 * step), dtype=np.int64)
            if len(cand) == 0:
                break
            d = P[cand] - P[cur]
            dist = np.linalg.norm(d, axis=1)
            ok = (dist >= 0.6 * step) & (min_prev[cand] >= 0.6 * lane) & ~taken[cand]
            if not ok.any():
                break
            cand, d, dist = cand[ok], d[ok], dist[ok]
            dirs = d / dist[:, None]
            if heading is None:
                score = dirs @ unit(rng.standard_normal(3))
            else:
                score = dirs @ heading
                if not (score >= cos_turn).any():
                    break
                score = np.where(score >= cos_turn, score, -np.inf)
            score = score + 0.1 * rng.standard_normal(len(score)) - 0.3 * np.abs(dist / step - 1.0)
            j = int(np.argmax(score))
            heading = dirs[j] if heading is None else unit(0.5 * (dirs[j] + heading))
            cur = int(cand[j])
        for k in mine:
            min_prev = np.minimum(min_prev, np.linalg.norm(P - P[k], axis=1))
        stroke += 1
        cur = int(np.argmax(np.where(~taken, min_prev, -np.inf)))
    return np.asarray(out_idx[:n_points]), np.asarray(out_stroke[:n_points])


def _probe_pose(tip_tracker, shaft_dir, to_tracker, probe):
    """T_tracker_probe with the tip at tip_tracker, tip axis along shaft_dir, fiducials facing the tracker."""
    y = -unit(shaft_dir)  # the probe's -y runs from the marker to the tip
    z = to_tracker - (to_tracker @ y) * y
    if np.linalg.norm(z) < 1e-6:
        z = np.cross(y, [1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.cross(y, [0.0, 1.0, 0.0])
    z = unit(z)
    x = np.cross(y, z)
    R = np.stack([x, y, z], 1)
    return from_rt(R, tip_tracker - R @ probe.tip_mm)


def digitise(
    surface_points_femur,
    surface_normals_femur,
    n_points,
    T_femurMarker_femur,
    *,
    rng,
    tip_noise_mm=0.25,
    model=None,
    T_tracker_femurMarker=None,
    probe=None,
    femur_marker=None,
    spacing_mm=None,
    max_tilt_deg=30.0,
    return_details=False,
):
    """Digitise the exposed femur surface with a tracked probe; returns P_f (n_points, 3) in the femurMarker frame.

    surface_points_femur (N, 3) mm, femur frame (e.g. ``exposed_femur_points``); normals (N, 3)
    outward or None (estimated by PCA). The tip visits surface points along painting strokes
    (``paint_strokes``), gets isotropic Gaussian tip noise of 3-D RMS ``tip_noise_mm`` (contact
    and tip-calibration error), and, when ``model`` is given, each sample is a separate
    tracker reading of the probe and of the femur marker (``T_tracker_femurMarker`` true pose,
    required then): P_f = inv(meas T_tracker_femurMarker) @ meas T_tracker_probe @ tip. The probe
    shaft is tilted up to ``max_tilt_deg`` from the surface normal, its fiducials face the tracker.
    With ``return_details`` returns (P_f, dict(indices, stroke_id, true_points_femurMarker)).
    """
    P = np.asarray(surface_points_femur, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3 or not np.all(np.isfinite(P)):
        raise TrackerError(f"surface_points_femur must be a finite (N, 3) array with N >= 3, got shape {P.shape}")
    if not (isinstance(n_points, (int, np.integer)) and n_points >= 1):
        raise TrackerError(f"n_points must be a positive int, got {n_points!r}")
    if tip_noise_mm < 0:
        raise TrackerError(f"tip_noise_mm must be >= 0, got {tip_noise_mm}")
    T_fm_f = _as_pose(T_femurMarker_femur, "T_femurMarker_femur")
    if surface_normals_femur is None:
        normals = point_cloud_normals(P)
    else:
        normals = np.asarray(surface_normals_femur, dtype=np.float64)
        if normals.shape != P.shape:
            raise TrackerError(f"surface_normals_femur shape {normals.shape} != points shape {P.shape}")
        normals = unit(normals)
    idx, stroke = paint_strokes(P, n_points, rng, spacing_mm=spacing_mm)
    true_fm = transform_points(T_fm_f, P[idx])
    tips_fm = true_fm + rng.standard_normal(true_fm.shape) * (tip_noise_mm / np.sqrt(3.0))
    if model is not None:
        if T_tracker_femurMarker is None:
            raise TrackerError("digitise with a tracker model needs T_tracker_femurMarker (the true pose)")
        T_t_fm = _as_pose(T_tracker_femurMarker, "T_tracker_femurMarker")
        probe = probe or default_probe_marker()
        femur_marker = femur_marker or default_femur_marker()
        if probe.tip_mm is None:
            raise TrackerError(f"marker {probe.name!r} has no tip_mm: not a probe")
        n_t = normals[idx] @ (T_t_fm[:3, :3] @ T_fm_f[:3, :3]).T
        tips_t = transform_points(T_t_fm, tips_fm)
        out = np.empty_like(tips_fm)
        cos_max = np.cos(np.radians(max_tilt_deg))
        for i in range(len(idx)):
            # Shaft direction: into the surface, tilted by a random angle <= max_tilt_deg.
            while True:
                s = -n_t[i] + np.tan(np.radians(max_tilt_deg)) * rng.uniform(-1, 1, 3)
                s = unit(s)
                if -s @ n_t[i] >= cos_max:
                    break
            to_tracker = unit(-tips_t[i])
            T_t_probe = _probe_pose(tips_t[i], s, to_tracker, probe)
            T_t_probe_meas = measure_marker(T_t_probe, probe, model, rng)
            T_t_fm_meas = measure_marker(T_t_fm, femur_marker, model, rng)
            tip_meas = T_t_probe_meas[:3, :3] @ probe.tip_mm + T_t_probe_meas[:3, 3]
            out[i] = inverse(T_t_fm_meas)[:3, :3] @ tip_meas + inverse(T_t_fm_meas)[:3, 3]
        tips_fm = out
    if return_details:
        return tips_fm, {"indices": idx, "stroke_id": stroke, "true_points_femurMarker": true_fm}
    return tips_fm
