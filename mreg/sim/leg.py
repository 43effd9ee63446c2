"""The leg around the knee: its axes, the closed soft-tissue envelope, the anterior incision and its wound.

All in the femur frame (mm) of an assembled knee; ``mreg.sim.scene`` builds the scene on them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.se3_np import unit
from mreg.io.mesh import raycasting_scene
from mreg.sim.mesh_primitives import grid_triangles, make_mesh, ray_hits, smooth_noise
from mreg.sim.scene_parts import SceneError

_CAST_R = 130.0  # mm: envelope rays start this far from the centreline and look inwards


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


def posed_bone_meshes(knee):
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
    bones = bones or posed_bone_meshes(knee)
    s_top, s_bot = ax.hip_s + 15.0, ax.ankle_s - 45.0
    fine = np.arange(-150.0, 170.0, 3.0)
    s = np.concatenate([np.arange(s_bot, -150.0, 8.0), fine[(fine > s_bot) & (fine < s_top)], np.arange(170.0, s_top, 8.0), [s_top]])
    s = np.unique(s)
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    c, T, N, B = _centreline(ax, s)
    e = np.cos(theta)[None, :, None] * N[:, None] + np.sin(theta)[None, :, None] * B[:, None]
    prof = _profile_radius(s, theta)
    scene = raycasting_scene(list(bones.values()))
    t, _ = ray_hits(scene, c[:, None] + _CAST_R * e, -e)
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
    r = r + 0.6 * smooth_noise(rng, r.shape, (3.0, 2.5), wrap_axes=(1,))
    r = np.maximum(r, r_bone + cover - 1.5)
    return Envelope(s=s, theta=theta, centre=c, anterior=N, lateral=B, tangent=T, radius=r)


def envelope_mesh(env, cut=None, name="skin"):
    """Triangulate the envelope grid, closing both ends with domes; ``cut`` (S, A) bool drops quads."""
    P = env.points()
    S, A = env.radius.shape
    verts = [P.reshape(-1, 3)]
    tri = grid_triangles(S, A, wrap_cols=True)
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
    return make_mesh(np.concatenate(verts), np.concatenate(tris), name)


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


def widen_incision_to(inc, env, point, margin_mm=20.0):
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


def wound_walls(env, inc, bone_scene, rng, n=160, exposure=0.7):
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
    t, _ = ray_hits(bone_scene, P0, d)
    r_here = env.radius_at(s, th)
    depth = np.where(np.isfinite(t), np.minimum(t, r_here - 4.0), r_here - 4.0)
    depth = np.maximum(depth, 3.0)
    Pb = P0 + (depth + 2.0)[:, None] * d  # 2 mm inside the bone: closed seam
    top = P0 + 1.0 * e
    # Rows at absolute depths (skin 0-2.5, fat to ~9, muscle below), with a smooth random bulge.
    bulge = 1.5 + 1.5 * smooth_noise(rng, (n,), 6.0, wrap_axes=(0,))
    jitter = 0.7 * smooth_noise(rng, (n, 3), (4.0, 0), wrap_axes=(0,))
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
        tri = grid_triangles(rows, n, wrap_cols=True)
        bands[mat] = make_mesh(pts.reshape(-1, 3), tri, f"wound_{mat}")
    return bands, P0, e, Pb, to_c, depth
