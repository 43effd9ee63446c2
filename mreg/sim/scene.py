"""The surgical scene around an assembled knee, as labelled triangle meshes in the femur frame.

``build_scene(knee, exposure=...)`` returns a list of ``SceneMesh`` (mesh in mm in
the **femur** frame, ground-truth class, material name): the posed bones (the
articular surfaces split off as cartilage), a closed soft-tissue envelope around
thigh, knee and shin that follows the tibia with flexion, an anterior incision
whose size is set by ``exposure`` with skin/fat/muscle wound walls running down
to the bone, tissue remnants on the bone near the wound rim, retractors hooking
the wound edges, drapes, the table and the rig (hip ball-joint fixture and a shin
holder). Every part is built procedurally from parametric surfaces on grids.
With ``clutter`` (the ``scene`` config block) on, ``mreg.sim.props`` adds the clutter of a
real arthroplasty: retractors of several shapes, gloved hands, the femur marker, sponges,
suction, menisci, fat pad, drapes of several colours and the operating room.
The caller poses the whole scene with one ``T_world_femur``.

The scene's geometry is described in data_specs/scene.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.se3_np import unit
from mreg.io.frames import LABELS, LABEL_NAMES
from mreg.io.mesh import Mesh, raycasting_scene

MATERIALS = ("bone", "cartilage", "skin", "fat", "muscle", "remnant", "metal", "drape", "table", "rig",
             # the clutter of props.py (appended: the first ten keep their ids)
             "glove", "gauze", "gauze_bloody", "plastic", "marker", "drape_blue", "drape_green", "floor", "wall",
             "equipment")
DRAPE_MATERIALS = ("drape", "drape_blue", "drape_green")  # teal, blue, green
MATERIAL_IDS = {m: i for i, m in enumerate(MATERIALS)}

BONE_LABELS = {"femur": LABELS["femur"], "tibia": LABELS["tibia"], "fibula": LABELS["tibia"], "patella": LABELS["patella"]}

_CAST_R = 130.0  # mm: envelope rays start this far from the centreline and look inwards


class SceneError(ValueError):
    """Bad scene parameters or a knee that lacks what the scene needs."""


@dataclasses.dataclass(frozen=True)
class SceneMesh:
    """One scene part: ``mesh`` (mm, femur frame), ground-truth ``label`` (LABELS) and ``material`` (MATERIALS)."""

    mesh: Mesh
    label: int
    material: str
    name: str = ""

    def __post_init__(self):
        if int(self.label) not in LABEL_NAMES:
            raise SceneError(f"scene part {self.name!r}: label {self.label} is not one of {sorted(LABEL_NAMES)}")
        if self.material not in MATERIAL_IDS:
            raise SceneError(f"scene part {self.name!r}: material {self.material!r} is not one of {MATERIALS}")
        if len(self.mesh.triangles) == 0:
            raise SceneError(f"scene part {self.name!r} has no triangles")

    @property
    def material_id(self):
        return MATERIAL_IDS[self.material]


# --------------------------------------------------------------------------- small mesh helpers


def _mesh(vertices, triangles, name):
    return Mesh(vertices=np.asarray(vertices, np.float64), triangles=np.asarray(triangles, np.int32), name=name, source="parametric")


def _grid_triangles(n_rows, n_cols, wrap_cols=False, wrap_rows=False):
    """Triangles of a (n_rows, n_cols) vertex grid (row-major vertex ids)."""
    r = np.arange(n_rows if wrap_rows else n_rows - 1)
    c = np.arange(n_cols if wrap_cols else n_cols - 1)
    rr, cc = np.meshgrid(r, c, indexing="ij")
    r1, c1 = (rr + 1) % n_rows, (cc + 1) % n_cols
    a, b, d, e = rr * n_cols + cc, rr * n_cols + c1, r1 * n_cols + cc, r1 * n_cols + c1
    return np.concatenate([np.stack([a, d, b], -1).reshape(-1, 3), np.stack([b, d, e], -1).reshape(-1, 3)])


def _concat(meshes, name):
    vs, fs, off = [], [], 0
    for m in meshes:
        vs.append(m.vertices)
        fs.append(m.triangles + off)
        off += len(m.vertices)
    return _mesh(np.concatenate(vs), np.concatenate(fs), name)


def _from_o3d(m, name):
    return _mesh(np.asarray(m.vertices), np.asarray(m.triangles), name)


def _frame_z_to(direction):
    """Rotation (3, 3) whose third column is ``direction``."""
    z = unit(direction)
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = unit(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _cylinder(p0, p1, radius, resolution=24, name="cylinder"):
    import open3d as o3d

    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    h = float(np.linalg.norm(p1 - p0))
    m = _from_o3d(o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=h, resolution=resolution, split=2), name)
    T = np.eye(4)
    T[:3, :3] = _frame_z_to(p1 - p0)
    T[:3, 3] = (p0 + p1) / 2
    return m.transformed(T)


def _sphere(centre, radius, resolution=20, name="sphere"):
    import open3d as o3d

    m = _from_o3d(o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution), name)
    return dataclasses.replace(m, vertices=m.vertices + np.asarray(centre, float))


def _box(centre, axes, half_extents, name="box"):
    """Box with centre, rotation ``axes`` (3, 3) columns and half extents (3,)."""
    import open3d as o3d

    h = np.asarray(half_extents, float)
    m = _from_o3d(o3d.geometry.TriangleMesh.create_box(*(2 * h)), name)
    v = (m.vertices - h) @ np.asarray(axes).T + np.asarray(centre, float)
    return dataclasses.replace(m, vertices=v)


def _smooth_noise(rng, shape, sigma, wrap_axes=()):
    """Zero-mean, unit-std Gaussian-smoothed random field of ``shape``; ``sigma`` in samples per axis."""
    from scipy.ndimage import gaussian_filter

    f = rng.standard_normal(shape)
    mode = ["wrap" if a in wrap_axes else "reflect" for a in range(len(shape))]
    f = gaussian_filter(f, sigma, mode=mode)
    return (f - f.mean()) / (f.std() + 1e-12)


def _cast(scene, origins, directions):
    import open3d as o3d

    rays = np.concatenate([origins, directions], -1).astype(np.float32).reshape(-1, 6)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    return out["t_hit"].numpy().reshape(origins.shape[:-1]), out["geometry_ids"].numpy().reshape(origins.shape[:-1])


# --------------------------------------------------------------------------- the leg's axes


@dataclasses.dataclass(frozen=True)
class LegAxes:
    """Axes of the posed leg in the femur frame (mm, unit vectors).

    ``pivot`` is the epicondyle midpoint (the bend of the envelope), ``thigh_up`` points from the
    knee to the hip, ``shin_up`` from the ankle to the plateau, ``lateral`` from the medial to the
    lateral epicondyle, ``thigh_anterior`` / ``shin_anterior`` complete them. ``up`` is the bisector
    of the two anterior directions: the direction away from the table (the leg lies supine).
    """

    pivot: np.ndarray
    shin_point: np.ndarray
    thigh_up: np.ndarray
    shin_up: np.ndarray
    lateral: np.ndarray
    thigh_anterior: np.ndarray
    shin_anterior: np.ndarray
    up: np.ndarray
    hip_s: float
    ankle_s: float


def _landmark(knee, name):
    try:
        return np.asarray(knee.landmarks[name], dtype=np.float64).reshape(3)
    except (KeyError, AttributeError, TypeError) as e:
        raise SceneError(f"knee has no landmark {name!r} (need hip_centre, distal_centre, medial/lateral_epicondyle, "
                         f"trochlea, tibia_plateau_centre, ankle_centre)") from e


def leg_axes(knee):
    """LegAxes of a Knee (from its femur-frame landmarks)."""
    hip, dc = _landmark(knee, "hip_centre"), _landmark(knee, "distal_centre")
    med, lat = _landmark(knee, "medial_epicondyle"), _landmark(knee, "lateral_epicondyle")
    troch = _landmark(knee, "trochlea")
    plateau, ankle = _landmark(knee, "tibia_plateau_centre"), _landmark(knee, "ankle_centre")
    a_t = unit(hip - dc)
    a_s = unit(plateau - ankle)
    m = unit(lat - med)
    m_t = unit(m - (m @ a_t) * a_t)
    n_t = unit(np.cross(a_t, m_t))
    sign = 1.0 if n_t @ (troch - dc) >= 0 else -1.0
    n_t = sign * n_t
    m_s = unit(m - (m @ a_s) * a_s)
    n_s = sign * unit(np.cross(a_s, m_s))
    pivot = (med + lat) / 2
    shin_point = plateau + ((pivot - plateau) @ a_s) * a_s
    return LegAxes(pivot=pivot, shin_point=shin_point, thigh_up=a_t, shin_up=a_s, lateral=m_t, thigh_anterior=n_t,
                   shin_anterior=n_s, up=unit(n_t + n_s), hip_s=float((hip - pivot) @ a_t),
                   ankle_s=float((ankle - shin_point) @ a_s))


def _centreline(ax, s, blend_mm=50.0):
    """Centre points (S, 3) and frames (tangent, anterior, lateral), each (S, 3), at arc coordinates s (mm)."""
    s = np.asarray(s, float)
    w = np.clip((s + blend_mm) / (2 * blend_mm), 0.0, 1.0)
    w = (w * w * (3 - 2 * w))[:, None]

    def c_of(x):
        return w_of(x) * (ax.pivot + x[:, None] * ax.thigh_up) + (1 - w_of(x)) * (ax.shin_point + x[:, None] * ax.shin_up)

    def w_of(x):
        q = np.clip((x + blend_mm) / (2 * blend_mm), 0.0, 1.0)
        return (q * q * (3 - 2 * q))[:, None]

    c = c_of(s)
    T = unit(c_of(s + 0.5) - c_of(s - 0.5))
    N = np.cross(T, ax.lateral)
    N = unit(N) * np.sign(np.sum(N * (w * ax.thigh_anterior + (1 - w) * ax.shin_anterior), -1, keepdims=True))
    B = unit(np.cross(N, T)) 
    B = B * np.sign(B @ ax.lateral)[:, None]
    return c, T, N, B


# --------------------------------------------------------------------------- soft-tissue envelope

# Envelope radii from the centreline (mm) at knots of the arc coordinate s (mm from the knee pivot,
# + towards the hip): anterior, posterior, lateral, medial. The bone-coverage rule below overrides
# them wherever bone would come closer than a few mm to the skin.
_S_KNOTS = np.array([-1e4, -250.0, -120.0, -40.0, 0.0, 40.0, 120.0, 250.0, 1e4])
_R_KNOTS = np.array([
    [24, 36, 30, 30],   # ankle
    [28, 46, 40, 38],   # lower calf
    [30, 64, 48, 48],   # calf belly
    [30, 56, 48, 48],   # proximal shin
    [22, 56, 54, 56],   # knee (anterior: coverage decides)
    [36, 60, 56, 56],   # suprapatellar
    [55, 74, 64, 60],   # distal thigh
    [70, 86, 76, 70],   # mid thigh
    [76, 90, 84, 72],   # proximal thigh
], dtype=np.float64)


def _profile_radius(s, theta):
    """Envelope radius (S, A) from the anatomical profile: super-ellipse of the four half-axes."""
    R = np.stack([np.interp(s, _S_KNOTS, _R_KNOTS[:, k]) for k in range(4)], -1)  # (S, 4)
    c, sn = np.cos(theta)[None], np.sin(theta)[None]
    a = np.where(c >= 0, R[:, :1], R[:, 1:2])
    b = np.where(sn >= 0, R[:, 2:3], R[:, 3:4])
    p = 2.4
    return 1.0 / ((np.abs(c) / a) ** p + (np.abs(sn) / b) ** p) ** (1.0 / p)


@dataclasses.dataclass(frozen=True)
class Envelope:
    """The skin surface on a (S, A) grid of arc coordinate s and angle theta (0 anterior, +pi/2 lateral)."""

    s: np.ndarray  # (S,)
    theta: np.ndarray  # (A,)
    centre: np.ndarray  # (S, 3)
    anterior: np.ndarray  # (S, 3)
    lateral: np.ndarray  # (S, 3)
    tangent: np.ndarray  # (S, 3)
    radius: np.ndarray  # (S, A)

    def points(self):
        e = self.directions()
        return self.centre[:, None] + self.radius[..., None] * e

    def directions(self):
        c, sn = np.cos(self.theta), np.sin(self.theta)
        return c[None, :, None] * self.anterior[:, None] + sn[None, :, None] * self.lateral[:, None]

    def radius_at(self, s, theta):
        """Bilinear radius at arbitrary (s, theta) arrays."""
        i = np.clip(np.searchsorted(self.s, s) - 1, 0, len(self.s) - 2)
        fs = np.clip((s - self.s[i]) / (self.s[i + 1] - self.s[i]), 0, 1)
        dth = self.theta[1] - self.theta[0]
        tq = np.mod(theta, 2 * np.pi) / dth
        j = np.floor(tq).astype(int) % len(self.theta)
        ft = tq - np.floor(tq)
        j1 = (j + 1) % len(self.theta)
        r = self.radius
        return ((1 - fs) * ((1 - ft) * r[i, j] + ft * r[i, j1]) + fs * ((1 - ft) * r[i + 1, j] + ft * r[i + 1, j1]))

    def frame_at(self, s):
        """Centre, anterior, lateral (each (..., 3)) interpolated at arc coordinates s."""
        s = np.asarray(s, float)
        out = [np.stack([np.interp(s, self.s, a[:, k]) for k in range(3)], -1) for a in (self.centre, self.anterior, self.lateral)]
        return out[0], unit(out[1]), unit(out[2])

    def point_at(self, s, theta):
        c, n, b = self.frame_at(s)
        e = np.cos(theta)[..., None] * n + np.sin(theta)[..., None] * b
        return c + self.radius_at(s, theta)[..., None] * e, e


def _bone_meshes(knee):
    """Posed bone meshes in the femur frame: dict name -> Mesh."""
    out = {}
    for name, mesh in knee.meshes.items():
        T = np.eye(4) if name == "femur" else np.asarray(knee.T_femur_bone[name], dtype=np.float64)
        out[name] = mesh.transformed(T)
    if "femur" not in out or "tibia" not in out:
        raise SceneError(f"knee needs at least 'femur' and 'tibia' meshes, has {sorted(out)}")
    return out


def build_envelope(knee, bones=None, *, n_theta=112, seed=0):
    """The closed soft-tissue envelope (skin surface) of the leg as an Envelope grid.

    Radii follow the anatomical profile (thigh ~60-90 mm, knee ~55-65, shin ~40-55 mm from the
    bone axis) and cover every bone by at least 5 mm (anterior, over the patella and the tibial
    crest) to 9 mm (posterior).
    """
    ax = leg_axes(knee)
    bones = bones or _bone_meshes(knee)
    s_top, s_bot = ax.hip_s + 15.0, ax.ankle_s - 45.0
    fine = np.arange(-150.0, 170.0, 3.0)
    s = np.concatenate([np.arange(s_bot, -150.0, 8.0), fine[(fine > s_bot) & (fine < s_top)], np.arange(170.0, s_top, 8.0), [s_top]])
    s = np.unique(s)
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    c, T, N, B = _centreline(ax, s)
    e = np.cos(theta)[None, :, None] * N[:, None] + np.sin(theta)[None, :, None] * B[:, None]
    prof = _profile_radius(s, theta)
    scene = raycasting_scene(list(bones.values()))
    t, _ = _cast(scene, c[:, None] + _CAST_R * e, -e)
    r_bone = np.where(np.isfinite(t), _CAST_R - t, 0.0)
    # Inner (posterior) side of a strong bend: rays there may reach the other segment's bone.
    r_bone = np.where(np.cos(theta)[None] < -0.3, np.minimum(r_bone, prof + 20.0), r_bone)
    from scipy.ndimage import maximum_filter

    # Bone between neighbouring rays (thin fibula, malleolus) must stay covered too.
    r_bone = maximum_filter(r_bone, size=(3, 3), mode=["nearest", "wrap"])
    cover = 5.0 + 4.0 * (1 - np.cos(theta))[None] / 2
    r = np.maximum(prof, r_bone + cover)
    from scipy.ndimage import gaussian_filter

    r = gaussian_filter(r, (1.5, 1.2), mode=["nearest", "wrap"])
    rng = np.random.default_rng(seed)
    r = r + 0.6 * _smooth_noise(rng, r.shape, (3.0, 2.5), wrap_axes=(1,))
    r = np.maximum(r, r_bone + cover - 1.5)
    return Envelope(s=s, theta=theta, centre=c, anterior=N, lateral=B, tangent=T, radius=r)


def _envelope_mesh(env, cut=None, name="skin"):
    """Triangulate the envelope grid, closing both ends with domes; ``cut`` (S, A) bool drops quads."""
    P = env.points()
    S, A = env.radius.shape
    verts = [P.reshape(-1, 3)]
    tri = _grid_triangles(S, A, wrap_cols=True)
    if cut is not None:
        # A quad (i, j) is dropped when all four corners lie inside the cut.
        q = cut[:-1] & cut[1:] & np.roll(cut[:-1], -1, 1) & np.roll(cut[1:], -1, 1)
        q = q.reshape(-1)
        keep = np.concatenate([~q, ~q])
        tri = tri[keep]
    tris = [tri]
    n = S * A
    for end, sign in ((0, -1.0), (S - 1, 1.0)):
        ring = P[end]
        cen, tang = env.centre[end], env.tangent[end]
        rr = env.radius[end]
        prev = end * A + np.arange(A)
        for k, ang in enumerate(np.linspace(0, np.pi / 2, 6)[1:-1]):
            new = cen + np.cos(ang) * (ring - cen) + sign * np.sin(ang) * 0.6 * rr.mean() * tang
            verts.append(new)
            ids = n + np.arange(A)
            n += A
            tris.append(_ring_band(prev, ids, flip=sign < 0))
            prev = ids
        verts.append((cen + sign * 0.6 * rr.mean() * tang)[None])
        apex = n
        n += 1
        j = np.arange(A)
        fan = np.stack([prev[j], prev[(j + 1) % A], np.full(A, apex)], -1)
        tris.append(fan[:, ::-1] if sign < 0 else fan)
    return _mesh(np.concatenate(verts), np.concatenate(tris), name)


def _ring_band(a, b, flip=False):
    A = len(a)
    j = np.arange(A)
    j1 = (j + 1) % A
    t = np.concatenate([np.stack([a[j], a[j1], b[j]], -1), np.stack([a[j1], b[j1], b[j]], -1)])
    return t[:, ::-1] if flip else t


# --------------------------------------------------------------------------- incision and wound


@dataclasses.dataclass(frozen=True)
class Incision:
    """Anterior incision: an ellipse on the skin in (s, theta), from s_lo to s_hi, angular half-width."""

    s_lo: float
    s_hi: float
    theta_c: float
    half_width_mm: float

    def inside(self, s, theta, radius):
        sc, hl = (self.s_hi + self.s_lo) / 2, (self.s_hi - self.s_lo) / 2
        dth = np.angle(np.exp(1j * (theta - self.theta_c)))
        return ((s - sc) / hl) ** 2 + (dth * radius / self.half_width_mm) ** 2 < 1.0

    def boundary(self, env, n=160):
        """Rim points: (s, theta) arrays of n points around the ellipse on the skin."""
        phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
        sc, hl = (self.s_hi + self.s_lo) / 2, (self.s_hi - self.s_lo) / 2
        s = sc + hl * np.cos(phi)
        th = self.theta_c
        for _ in range(3):  # angular half-width from the arc length at the local radius
            th = self.theta_c + np.sin(phi) * self.half_width_mm / env.radius_at(s, th)
        return s, th


def make_incision(knee, env, exposure):
    """The incision for ``exposure`` in [0, 1]: 0 = ~45x24 mm window over the trochlea, 1 = ~200x90 mm."""
    if not 0.0 <= exposure <= 1.0:
        raise SceneError(f"exposure must lie in [0, 1], got {exposure}")
    ax = leg_axes(knee)
    troch = _landmark(knee, "trochlea")
    s_c = float((troch - ax.pivot) @ ax.thigh_up) + 12.0
    e = float(exposure)
    # Medial parapatellar: a small window lies medial of the patella, over the medial trochlea.
    return Incision(s_lo=s_c - (18.0 + 62.0 * e), s_hi=s_c + (26.0 + 92.0 * e), theta_c=-(0.45 - 0.37 * e),
                    half_width_mm=12.0 + 33.0 * e)


def _widen_to(inc, env, point, margin_mm=20.0):
    """The incision widened (and re-centred in theta) so that ``point`` lies inside it with a margin.

    The ellipse keeps its medial edge and its length (lengthened where ``point`` lies beyond an
    end), so an everted patella beside the lateral condyle lies open in the wound.
    """
    s_p = float((point - env.centre[np.argmin(np.abs(env.s))]) @ env.tangent[np.argmin(np.abs(env.s))])
    c, n, b = env.frame_at(np.array([s_p]))
    d = point - c[0]
    th_p = float(np.arctan2(d @ b[0], d @ n[0]))
    sc = (inc.s_hi + inc.s_lo) / 2
    r = float(env.radius_at(np.array([sc]), np.array([inc.theta_c]))[0])
    lo, hi = inc.theta_c - inc.half_width_mm / r, inc.theta_c + inc.half_width_mm / r
    dth = np.angle(np.exp(1j * (th_p - inc.theta_c)))
    if dth > 0:
        hi = max(hi, inc.theta_c + dth + margin_mm / r)
    else:
        lo = min(lo, inc.theta_c + dth - margin_mm / r)
    s_lo, s_hi = min(inc.s_lo, s_p - 2 * margin_mm), max(inc.s_hi, s_p + 2 * margin_mm)
    # at the point's s the ellipse is narrower than at its middle: widen by that factor
    q = min(((s_p - (s_lo + s_hi) / 2) / ((s_hi - s_lo) / 2)) ** 2, 0.75)
    half = (hi - lo) / 2 / np.sqrt(1 - q) if dth > 0 or dth < 0 else (hi - lo) / 2
    centre = hi - half if dth > 0 else lo + half
    return Incision(s_lo=s_lo, s_hi=s_hi, theta_c=float(centre), half_width_mm=float(half * r))


def _wound(env, inc, bone_scene, rng, n=160, exposure=0.7):
    """Wound wall bands (skin, fat, muscle meshes) and the rim/bottom loops.

    Each rim point is joined to the first bone point along a ray that runs inwards and tilts
    towards the wound's axis (the wound narrows with depth, as retracted tissue does).
    """
    s, th = inc.boundary(env, n)
    P0, e = env.point_at(s, th)
    sc = (inc.s_hi + inc.s_lo) / 2
    Pc, ec = env.point_at(np.array([sc]), np.array([inc.theta_c]))
    # Tangential direction towards the wound centre.
    to_c = Pc - P0
    to_c = unit(to_c - np.sum(to_c * e, -1, keepdims=True) * e)
    d = unit(-e + (0.45 - 0.2 * exposure) * to_c)
    t, _ = _cast(bone_scene, P0, d)
    r_here = env.radius_at(s, th)
    depth = np.where(np.isfinite(t), np.minimum(t, r_here - 4.0), r_here - 4.0)
    depth = np.maximum(depth, 3.0)
    Pb = P0 + (depth + 2.0)[:, None] * d  # 2 mm inside the bone: closed seam
    top = P0 + 1.0 * e
    # Rows at absolute depths (skin 0-2.5, fat to ~9, muscle below), with a smooth random bulge.
    bulge = 1.5 + 1.5 * _smooth_noise(rng, (n,), 6.0, wrap_axes=(0,))
    jitter = 0.7 * _smooth_noise(rng, (n, 3), (4.0, 0), wrap_axes=(0,))
    bands = {}
    dtot = depth + 3.0
    edges = {"skin": (0.0, 2.5), "fat": (2.5, 9.0), "muscle": (9.0, None)}
    for mat, (a, b) in edges.items():
        fa = np.clip(a / dtot, 0, 1)
        fb = np.ones_like(dtot) if b is None else np.clip(b / dtot, 0, 1)
        rows = 2 if mat != "muscle" else 7
        fr = fa[None] + (fb - fa)[None] * np.linspace(0, 1, rows)[:, None]  # (rows, n)
        pts = top[None] + fr[..., None] * (Pb - top)[None]
        bump = (np.sin(np.pi * fr) * bulge[None])[..., None] * to_c[None]
        if mat != "skin":
            bump = bump + (np.sin(np.pi * fr)[..., None] * jitter[None])
        pts = pts + bump
        tri = _grid_triangles(rows, n, wrap_cols=True)
        bands[mat] = _mesh(pts.reshape(-1, 3), tri, f"wound_{mat}")
    return bands, P0, e, Pb, to_c, depth


# --------------------------------------------------------------------------- remnants


def _remnants(femur, rim_bottom, rng, n_patches=8):
    """Thin tissue patches conforming to the femur near the wound's bottom loop.

    Each patch is the femur's surface within 5-12 mm of a seed point (subdivided once), lifted
    along the vertex normals by a dome of 0.8-2.5 mm height.
    """
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(femur.vertices, np.float64)), o3d.utility.Vector3iVector(np.array(femur.triangles, np.int32)))
    m.compute_vertex_normals()
    V, F = femur.vertices, femur.triangles
    nrm = np.asarray(m.vertex_normals)
    # Seeds: femur vertices near the bottom loop (where the wound wall meets the bone).
    from scipy.spatial import cKDTree

    tree = cKDTree(rim_bottom)
    dist, _ = tree.query(V)
    cand = np.flatnonzero(dist < 6.0)
    if len(cand) == 0:
        return []
    seeds = rng.choice(cand, size=min(n_patches, len(cand)), replace=False)
    patches = []
    for k, i in enumerate(seeds):
        rho = rng.uniform(5.0, 12.0)
        h = rng.uniform(0.8, 2.5)
        dv = np.linalg.norm(V - V[i], axis=1)
        inside = dv < rho
        ftri = F[np.all(inside[F], axis=1)]
        if len(ftri) < 2:
            continue
        used = np.unique(ftri)
        remap = -np.ones(len(V), int)
        remap[used] = np.arange(len(used))
        pm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(V[used], np.float64)), o3d.utility.Vector3iVector(np.array(remap[ftri], np.int32)))
        pm.vertex_normals = o3d.utility.Vector3dVector(np.array(nrm[used], np.float64))
        pm = pm.subdivide_midpoint(1)
        pv, pn = np.asarray(pm.vertices), unit(np.asarray(pm.vertex_normals))
        q = np.clip(np.linalg.norm(pv - V[i], axis=1) / rho, 0, 1)
        lift = 0.3 + h * (1 - q**2) ** 2 * (1 + 0.25 * rng.standard_normal(len(pv)))
        patches.append(_mesh(pv + lift[:, None] * pn, np.asarray(pm.triangles), f"remnant_{k}"))
    return patches


# --------------------------------------------------------------------------- retractors


def _sweep_rect(path, width_dir, widths, thicks, name):
    """Closed box-section tube along ``path`` (P, 3); width along ``width_dir`` (P, 3)."""
    path = np.asarray(path, float)
    tang = np.gradient(path, axis=0)
    tang = unit(tang)
    w = width_dir - np.sum(width_dir * tang, -1, keepdims=True) * tang
    w = unit(w)
    h = np.cross(tang, w)
    corners = []
    for sw, sh in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        corners.append(path + sw * (widths / 2)[:, None] * w + sh * (thicks / 2)[:, None] * h)
    V = np.stack(corners, 1)  # (P, 4, 3)
    P = len(path)
    tri = _grid_triangles(P, 4, wrap_cols=True)
    caps = np.array([[0, 2, 1], [0, 3, 2]])
    tri = np.concatenate([tri, caps, (caps[:, ::-1] + (P - 1) * 4)])
    return _mesh(V.reshape(-1, 3), tri, name)


def _polyline_spline(ctrl, n=40):
    from scipy.interpolate import CubicSpline

    ctrl = np.asarray(ctrl, float)
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))])
    cs = CubicSpline(d, ctrl, bc_type="natural")
    return cs(np.linspace(0, d[-1], n))


def _retractor(P0, e, Pb, to_c, rng, name):
    """A Hohmann-style retractor: blade down the wound wall with a hooked tip, bent over the rim, handle outwards."""
    out = -to_c
    wall = unit(Pb - P0)
    deep = P0 + 0.85 * (Pb - P0)
    ctrl = [
        deep + 3.0 * to_c + 3.0 * wall,  # hooked tip, over the bone edge
        deep + 2.5 * to_c,
        P0 + 0.45 * (Pb - P0) + 2.5 * to_c,
        P0 + 2.5 * to_c + 2.0 * e,
        P0 + 10.0 * out + 7.0 * e,
        P0 + 45.0 * out + 28.0 * e,
        P0 + (95.0 + rng.uniform(-10, 10)) * out + (60.0 + rng.uniform(-10, 15)) * e,
    ]
    path = _polyline_spline(ctrl, 44)
    width_dir = np.cross(e, out)[None].repeat(len(path), 0)
    frac = np.linspace(0, 1, len(path))
    widths = np.interp(frac, [0, 0.03, 0.45, 0.6, 1], [14.0, 20.0, 20.0, 13.0, 13.0])
    thicks = np.interp(frac, [0, 0.45, 0.6, 1], [1.4, 1.6, 3.0, 3.0])
    blade = _sweep_rect(path, width_dir, widths, thicks, name)
    grip_dir = unit(path[-1] - path[-4])
    grip = _cylinder(path[-1] - 5 * grip_dir, path[-1] + 80 * grip_dir, 9.0, 20, name + "_grip")
    return _concat([blade, grip], name)


# --------------------------------------------------------------------------- drapes, table, rig


def _drape_sleeve(env, s_range, rng, gap=5.0, name="drape"):
    """A wavy open tube of drape over the envelope for s in s_range (with folds)."""
    lo, hi = s_range
    if hi - lo < 10:
        return None
    s = np.linspace(lo, hi, max(3, int((hi - lo) / 8)))
    A = 96
    theta = np.linspace(0, 2 * np.pi, A, endpoint=False)
    ss, tt = np.meshgrid(s, theta, indexing="ij")
    P, e = env.point_at(ss, tt)
    folds = 3.0 * np.sin(9 * tt + 0.03 * ss + rng.uniform(0, 6.3)) * (0.5 + 0.5 * np.sin(0.02 * ss + rng.uniform(0, 6.3)))
    folds = folds + 2.0 * _smooth_noise(rng, ss.shape, (2.0, 3.0), wrap_axes=(1,))
    P = P + (gap + np.abs(folds))[..., None] * e
    return _mesh(P.reshape(-1, 3), _grid_triangles(len(s), A, wrap_cols=True), name)


def _table_and_sheet(env, ax, rng):
    """Table box under the leg and a wavy drape sheet on it. Returns (table, sheet, table_top_point)."""
    P = env.points().reshape(-1, 3)
    up = ax.up
    along = unit(ax.thigh_up - (ax.thigh_up @ up) * up)
    side = np.cross(up, along)
    h = float(np.min(P @ up)) - 2.0
    proj = P @ along
    lo, hi = float(proj.min()) - 150.0, float(proj.max()) + 150.0
    cen_side = float(np.mean(P @ side))
    top_c = h * up + (lo + hi) / 2 * along + cen_side * side
    axes = np.stack([along, side, up], 1)
    table = _box(top_c - 20.0 * up - 4.0 * up, axes, [(hi - lo) / 2, 300.0, 20.0], "table")
    # Sheet: height field over the table top, a little above it, hanging over the sides. Its
    # waves are some 35 mm wide and more, so ~18 x 23 mm cells render them to < 0.1 mm (a finer
    # grid only costs rays: every triangle edge in view makes the adaptive cast cast); 10 mm
    # cells where it folds over the table's edges.
    nu = 60
    u = np.linspace(lo, hi, nu)
    edge = np.linspace(300.0, 340.0, 5)[1:]
    v = np.concatenate([-edge[::-1], np.linspace(-300.0, 300.0, 27), edge])
    nv = len(v)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    z = 1.5 + 4.0 * (1 + _smooth_noise(rng, uu.shape, (2.0, 1.5))) + 3.0 * np.sin(uu / 37.0 + rng.uniform(0, 6)) * np.cos(vv / 53.0)
    z = np.maximum(z, 0.5)
    over = np.clip(np.abs(vv) - 300.0, 0, None)
    z = z - 6.0 * over  # hangs down over the table edges
    pts = top_c[None, None] + (uu - (lo + hi) / 2)[..., None] * along + vv[..., None] * side + z[..., None] * up
    sheet = _mesh(pts.reshape(-1, 3), _grid_triangles(nu, nv), "drape_sheet")
    return table, sheet, top_c


def _rig(env, ax, table_top, rng):
    """Hip ball-joint fixture at the proximal end and a shin holder, standing on the table."""
    up = ax.up
    h_table = float(table_top @ up)
    parts = []
    # Cup over the proximal end of the thigh, a ball on a stem, a post down to the table.
    c_top, T_top, r_top = env.centre[-1], env.tangent[-1], float(env.radius[-1].mean())
    cup = _sphere(c_top, r_top * 0.95 + 8.0, 28, "hip_cup")
    v = cup.vertices
    keep_v = (v - c_top) @ T_top > -0.15 * r_top
    tri = cup.triangles[np.all(keep_v[cup.triangles], 1)]
    parts.append(dataclasses.replace(cup, triangles=tri))
    ball_c = c_top + (r_top + 35.0) * T_top
    parts.append(_cylinder(c_top + r_top * 0.8 * T_top, ball_c, 10.0, 20, "hip_stem"))
    parts.append(_sphere(ball_c, 24.0, 20, "hip_ball"))
    socket = ball_c + 10.0 * T_top
    foot = socket - (socket @ up - h_table) * up
    parts.append(_cylinder(ball_c, foot, 14.0, 20, "hip_post"))
    parts.append(_box(foot + 6.0 * up, np.stack([T_top - (T_top @ up) * up + 1e-9, np.cross(up, unit(T_top - (T_top @ up) * up + 1e-9)), up], 1)
                      if abs(T_top @ up) < 0.99 else np.eye(3), [60.0, 60.0, 6.0], "hip_base"))
    # Shin holder: a cradle (half tube) under the distal shin on a post.
    s_h = ax.ankle_s + 70.0
    cen, n, b = env.frame_at(np.array([s_h]))
    cen = cen[0]
    th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ss = np.linspace(s_h - 30, s_h + 30, 6)
    SS, TT = np.meshgrid(ss, th, indexing="ij")
    P, e = env.point_at(SS, TT)
    below = np.sum(e * up, -1) < -0.2
    P = P + 4.0 * e
    grid = _grid_triangles(len(ss), len(th), wrap_cols=True)
    keep = np.all(below.reshape(-1)[grid], 1)
    if np.any(keep):
        parts.append(_mesh(P.reshape(-1, 3), grid[keep], "shin_cradle"))
        low = P.reshape(-1, 3)[np.argmin(P.reshape(-1, 3) @ up)]
        parts.append(_cylinder(low, low - (low @ up - h_table) * up, 10.0, 16, "shin_post"))
    return parts


# --------------------------------------------------------------------------- cartilage split


def _split_articular(mesh, ax, bone):
    """(bone part, cartilage part) of a femur or tibia: the articular surfaces are cartilage."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(mesh.vertices, np.float64)), o3d.utility.Vector3iVector(np.array(mesh.triangles, np.int32)))
    m.compute_triangle_normals()
    fn = np.asarray(m.triangle_normals)
    fc = mesh.vertices[mesh.triangles].mean(1)
    if bone == "femur":
        h = (fc - ax.pivot) @ ax.thigh_up
        h0 = float(np.min((mesh.vertices - ax.pivot) @ ax.thigh_up))
        art = ((h - h0) < 48.0) & (np.abs(fn @ ax.lateral) < 0.55) & ~((fn @ ax.thigh_up > 0.5))
        # The anterior trochlea stops ~45 mm above the distal tip; posterior condyles ~40 mm.
        art &= ~((fn @ ax.thigh_anterior < -0.3) & ((h - h0) > 40.0))
    else:
        h = (fc - ax.shin_point) @ ax.shin_up
        h1 = float(np.max((mesh.vertices - ax.shin_point) @ ax.shin_up))
        art = ((h1 - h) < 8.0) & (fn @ ax.shin_up > 0.6)
    parts = []
    for sel, mat in ((~art, "bone"), (art, "cartilage")):
        if np.any(sel):
            parts.append((_mesh(mesh.vertices, mesh.triangles[sel], f"{bone}_{mat}"), mat))
    return parts


# --------------------------------------------------------------------------- the scene


def build_scene(knee, *, exposure=0.7, n_retractors=2, remnants=True, seed=0, drapes=True, rig=True, table=True,
                retractors=True, clutter=None, clutter_key=(0, 0)):
    """The full surgical scene for a Knee, as a list of SceneMesh in the femur frame (mm).

    ``exposure`` in [0, 1] sets the incision (0: small window over the trochlea, 1: maximum
    exposure of the distal femur); ``n_retractors`` retractors hook the wound edges (medial and
    lateral first; -1: a number drawn in ``clutter.retractor_count_range``); ``remnants`` adds
    tissue patches on the femur near the rim; ``seed`` drives all random shape detail. About
    100-140k triangles in all.

    ``clutter``: None, or the ``scene`` config block (mreg/sim/defaults.py); with
    ``clutter.clutter`` on, the wound and room get the props of ``mreg.sim.props`` (retractors
    of several shapes, gloved hands, the femur marker, sponges, suction, menisci, fat pad, the
    patella's cartilage, a distally longer incision, drapes of several colours, the operating
    room), all drawn from ``np.random.default_rng([*clutter_key, 184])`` (``clutter_key`` =
    (config seed, capture session)); the parts of the tidy scene keep their order and come first.
    With ``clutter`` None or off (and ``n_retractors`` >= 0) the scene is exactly the tidy one.
    """
    if not 0.0 <= float(exposure) <= 1.0:
        raise SceneError(f"exposure must lie in [0, 1], got {exposure}")
    if int(n_retractors) < -1 or int(n_retractors) > 6:
        raise SceneError(f"n_retractors must be -1 (drawn) or 0..6, got {n_retractors}")
    if int(n_retractors) == -1 and clutter is None:
        raise SceneError("n_retractors = -1 draws the number from the scene config: pass clutter=cfg.scene")
    rng = np.random.default_rng(seed)
    prng = np.random.default_rng([int(k) for k in clutter_key] + [184])
    on = clutter is not None and bool(clutter.clutter)
    if int(n_retractors) == -1:
        lo, hi = (int(k) for k in clutter.retractor_count_range)
        if not 0 <= lo <= hi <= 6:
            raise SceneError(f"scene.retractor_count_range must be 0 <= low <= high <= 6, got {(lo, hi)}")
        n_retractors = int(prng.integers(lo, hi + 1))
    if on:
        from mreg.sim import props
    ax = leg_axes(knee)
    bones = _bone_meshes(knee)
    parts = []
    for name, mesh in bones.items():
        if name in ("femur", "tibia"):
            for sub, mat in _split_articular(mesh, ax, name):
                parts.append(SceneMesh(sub, BONE_LABELS[name], mat, sub.name))
        elif name == "patella" and on:
            for sub, mat in props.split_patella(mesh, np.asarray(knee.T_femur_bone["patella"])[:3, :3]):
                parts.append(SceneMesh(sub, BONE_LABELS[name], mat, sub.name))
        else:
            parts.append(SceneMesh(mesh, BONE_LABELS.get(name, LABELS["background"]), "bone", name))
    bone_scene = raycasting_scene(list(bones.values()))
    env = build_envelope(knee, bones, seed=int(rng.integers(1 << 31)))
    inc = make_incision(knee, env, float(exposure))
    if on:  # the arthrotomy runs on to the tibial tuberosity
        inc = dataclasses.replace(inc, s_lo=inc.s_lo - float(prng.uniform(*clutter.incision_distal_mm)))
        if bool(clutter.expose_patella) and "patella" in bones and getattr(knee, "patella", "") == "everted":
            inc = _widen_to(inc, env, np.asarray(knee.landmarks["patella_centre"], float), margin_mm=float(prng.uniform(*clutter.patella_margin_mm)))
    ss, tt = np.meshgrid(env.s, env.theta, indexing="ij")
    cut = inc.inside(ss, tt, env.radius)
    parts.append(SceneMesh(_envelope_mesh(env, cut, "skin"), LABELS["soft_tissue"], "skin", "skin"))
    bands, P0, e, Pb, to_c, depth = _wound(env, inc, bone_scene, rng, exposure=float(exposure))
    for mat, mesh in bands.items():
        parts.append(SceneMesh(mesh, LABELS["soft_tissue"], mat, mesh.name))
    if remnants:
        # Loop points that lie on the femur.
        fscene = raycasting_scene([bones["femur"]])
        import open3d as o3d

        dist = fscene.compute_distance(o3d.core.Tensor(Pb.astype(np.float32))).numpy()
        on_femur = Pb[dist < 4.0]
        if len(on_femur):
            for patch in _remnants(bones["femur"], on_femur, rng, n_patches=6 + int(4 * exposure)):
                parts.append(SceneMesh(patch, LABELS["soft_tissue"], "remnant", patch.name))
    wound = grips = None
    if on:
        wound = props.make_wound(P0, e, Pb, to_c)
    if retractors and n_retractors > 0 and on:
        ret_parts, grips = props.retractors(wound, n_retractors, tuple(clutter.retractor_shapes),
                                            props.BoneClearance(bones.values()), prng)
        parts.extend(ret_parts)
    elif retractors and n_retractors > 0:
        n = len(P0)
        starts = [n // 4, 3 * n // 4, n // 2, 0, n // 8, 5 * n // 8][:n_retractors]
        for k, j in enumerate(starts):
            j = (j + int(rng.integers(-6, 7))) % n
            r = _retractor(P0[j], e[j], Pb[j], to_c[j], rng, f"retractor_{k}")
            parts.append(SceneMesh(r, LABELS["instrument"], "metal", r.name))
    sleeve_mat = sheet_mat = "drape"
    if on:
        choices = tuple(clutter.drape_materials)
        if not choices or any(m not in DRAPE_MATERIALS for m in choices):
            raise SceneError(f"scene.drape_materials must be a non-empty subset of {DRAPE_MATERIALS}, got {choices}")
        sleeve_mat = choices[int(prng.integers(len(choices)))]
        sheet_mat = choices[int(prng.integers(len(choices)))] if prng.uniform() < 0.3 else sleeve_mat
    if drapes:
        margin = 60.0
        for rng_s, nm in (((inc.s_hi + margin, env.s[-1] - 5.0), "drape_thigh"), ((env.s[0] + 5.0, inc.s_lo - margin), "drape_shin")):
            sl = _drape_sleeve(env, rng_s, rng, name=nm)
            if sl is not None:
                parts.append(SceneMesh(sl, LABELS["background"], sleeve_mat, nm))
    top = None
    if table or rig or drapes or on:
        tab, sheet, top = _table_and_sheet(env, ax, rng)
        if table:
            parts.append(SceneMesh(tab, LABELS["background"], "table", "table"))
        if drapes:
            parts.append(SceneMesh(sheet, LABELS["background"], sheet_mat, "drape_sheet"))
        if rig:
            for p in _rig(env, ax, top, rng):
                parts.append(SceneMesh(p, LABELS["background"], "rig", p.name))
    if on:
        parts.extend(_clutter(knee, bones, ax, wound, grips or [], top, sleeve_mat, clutter, prng))
    return parts


def _clutter(knee, bones, ax, wound, grips, table_top, sleeve_mat, cfg, prng):
    """The props of ``mreg.sim.props`` for a scene with clutter on (see build_scene), in a fixed draw order."""
    from mreg.sim import props

    clearance = props.BoneClearance(bones.values())
    out = []
    if bool(cfg.wound_contents):
        out += props.menisci(knee, bones, prng)
        out += props.fat_pad(knee, clearance, prng)
    if bool(cfg.femur_marker):
        T = np.linalg.inv(props.femur_marker_pose(knee))
        from mreg.sim.optical_tracker import default_femur_marker

        out += props.femur_marker(bones["femur"], T, default_femur_marker().fiducials_mm)
    n_hands = int(prng.integers(0, int(cfg.n_hands_max) + 1))
    hands, _ = props.gloved_hands(wound, grips, ax.up, clearance, prng, n_hands=n_hands,
                                  cover_range=tuple(cfg.hand_cover_range), hold_prob=float(cfg.hand_hold_prob),
                                  sleeve_material=sleeve_mat)
    out += hands
    out += props.sponges(wound, clearance, prng, n=int(prng.integers(0, int(cfg.n_sponges_max) + 1)),
                         blood_prob=float(cfg.sponge_blood_prob))
    if prng.uniform() < float(cfg.suction_prob):
        out += props.suction(wound, clearance, table_top, ax.up, prng)
    if bool(cfg.room):
        out += props.operating_room(ax, table_top, prng, wall_distance_mm=tuple(cfg.wall_distance_mm),
                                    equipment_distance_mm=tuple(cfg.equipment_distance_mm),
                                    floor_below_table_mm=tuple(cfg.floor_below_table_mm), drape_material=sleeve_mat)
    return out


def scene_triangle_count(parts):
    """Total number of triangles of a scene."""
    return int(sum(len(p.mesh.triangles) for p in parts))


def exposed_femur_points(knee, exposure=1.0, n=2000, seed=0, *, n_views=64, rays_per_view=6000, clutter=None,
                         clutter_key=(0, 0), n_retractors=2):
    """Femur-frame points (N, 3) on the femur that are visible through the incision from above.

    Casts rays from ``n_views`` viewpoints on a cap of directions (within 55 deg of the wound's
    outward normal, 250-450 mm away) at the wound opening through the scene built with
    ``exposure`` (remnants included, retractors left out: the surgeon moves them while
    digitising); keeps the first hits on the femur, thinned on a 1.5 mm grid and subsampled to n.
    ``clutter`` / ``clutter_key`` / ``n_retractors``: the session's, as ``build_scene`` took them, so the
    incision is the session's (its distal extension, its widening over the patella); of the scene
    only the bones and tissue stand in the way (hands, sponges, suction and instruments are moved
    aside while digitising).
    """
    if n <= 0:
        raise SceneError(f"n must be positive, got {n}")
    rng = np.random.default_rng(seed)
    parts = build_scene(knee, exposure=exposure, retractors=False, seed=seed, clutter=clutter, clutter_key=clutter_key,
                        n_retractors=n_retractors)
    anatomy_labels = {LABELS[k] for k in ("femur", "tibia", "patella", "soft_tissue")}
    parts = [p for p in parts if p.label in anatomy_labels]
    scene = raycasting_scene([p.mesh for p in parts])
    labels = np.array([p.label for p in parts])
    env = build_envelope(knee, seed=0)
    inc = make_incision(knee, env, exposure)
    sc = (inc.s_hi + inc.s_lo) / 2
    Pc, ec = env.point_at(np.array([sc]), np.array([inc.theta_c]))
    Pc, ec = Pc[0], ec[0]
    s_b, th_b = inc.boundary(env, 64)
    rim, _ = env.point_at(s_b, th_b)
    hits = []
    for _ in range(n_views):
        while True:
            d = unit(rng.standard_normal(3))
            if d @ ec > np.cos(np.radians(55)):
                break
        origin = Pc + rng.uniform(250, 450) * d
        # Targets: random points inside the opening (convex combos of the rim and the centre).
        w = rng.dirichlet(np.ones(3), rays_per_view)
        idx = rng.integers(0, len(rim), (rays_per_view, 2))
        tgt = w[:, :1] * Pc + w[:, 1:2] * rim[idx[:, 0]] + w[:, 2:3] * rim[idx[:, 1]]
        dirs = unit(tgt - origin)
        t, gid = _cast(scene, np.broadcast_to(origin, dirs.shape), dirs)
        ok = np.isfinite(t)
        ok[ok] = labels[gid[ok]] == LABELS["femur"]
        hits.append(origin + t[ok, None] * dirs[ok])
    pts = np.concatenate(hits) if hits else np.zeros((0, 3))
    if len(pts) == 0:
        raise SceneError(f"no femur surface is visible through the incision at exposure {exposure}")
    key = np.floor(pts / 1.5).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) > n:
        pts = pts[rng.choice(len(pts), n, replace=False)]
    return pts
