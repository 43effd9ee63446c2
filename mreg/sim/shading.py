"""RGB shading of a rendered view: surgical spot light, Lambert + Blinn-Phong, procedural textures, blood, sensor noise.

``shade_rgb(render_view(...), T_world_cam, light=..., seed=...)`` turns the renderer's
per-pixel depth, normals and materials into a uint8 RGB image. Albedo textures are
looked up from precomputed value-noise tiles at the hit point's scene-frame position
(projected on the plane the normal faces most), so the texture sticks to the
surfaces as camera and leg move. A per-capture ``seed`` sets the blood pattern,
global gain, white balance and sensor noise. All vectorised NumPy (float32) over row blocks that stay in cache; per-material
parameters, textures, (n.h)^shininess and gamma come from precomputed lookup tables.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from mreg.geometry.se3_np import inverse
from mreg.sim.blocks import hit_column_span
from mreg.sim.scene_parts import MATERIALS

TILE = 256


class ShadingError(ValueError):
    """Bad shading input (missing render keys, malformed light)."""


@dataclasses.dataclass(frozen=True)
class SurgicalLight:
    """A spot light. Position and aim in the camera frame (mm) unless ``position_world`` is given.

    The default sits 120 mm above and 80 mm to the right of the camera, aimed along the view
    axis: bright enough that wet-tissue and bone highlights saturate at 255.
    """

    position_cam: tuple = (80.0, -120.0, -60.0)
    aim_cam: tuple = (0.0, 0.0, 400.0)  # point the spot is aimed at (camera frame)
    position_world: tuple | None = None
    aim_world: tuple | None = None
    intensity: float = 1.25
    inner_deg: float = 18.0
    outer_deg: float = 40.0
    reference_mm: float = 450.0  # distance at which the inverse-square falloff is 1
    ambient: float = 0.10
    shadow_residual: float = 0.0  # share of the light still reaching a point in its cast shadow (a large light head)


# Per material: albedo (linear RGB), texture amplitude, texture scale (mm per texel), ks, shininess.
_MAT = {
    "bone": ((0.80, 0.72, 0.52), 0.16, 0.35, 0.55, 28.0),
    "cartilage": ((0.74, 0.78, 0.86), 0.08, 0.50, 1.10, 70.0),
    "skin": ((0.74, 0.50, 0.36), 0.12, 0.45, 0.30, 18.0),
    "fat": ((0.88, 0.72, 0.34), 0.22, 0.30, 0.75, 40.0),
    "muscle": ((0.55, 0.11, 0.10), 0.28, 0.20, 0.85, 45.0),
    "remnant": ((0.70, 0.30, 0.26), 0.25, 0.25, 0.85, 40.0),
    "metal": ((0.58, 0.60, 0.63), 0.04, 1.00, 2.20, 220.0),
    "drape": ((0.12, 0.36, 0.44), 0.18, 0.60, 0.04, 6.0),
    "table": ((0.30, 0.30, 0.33), 0.05, 2.00, 0.35, 30.0),
    "rig": ((0.50, 0.51, 0.53), 0.05, 1.00, 1.00, 90.0),
    "glove": ((0.80, 0.72, 0.58), 0.04, 2.00, 0.45, 30.0),
    "gauze": ((0.88, 0.88, 0.86), 0.25, 0.40, 0.05, 6.0),
    "gauze_bloody": ((0.50, 0.06, 0.06), 0.30, 0.50, 0.40, 20.0),
    "plastic": ((0.80, 0.82, 0.84), 0.03, 2.00, 0.90, 60.0),
    "marker": ((0.62, 0.62, 0.64), 0.05, 1.00, 0.40, 10.0),
    "drape_blue": ((0.10, 0.20, 0.45), 0.18, 0.60, 0.04, 6.0),
    "drape_green": ((0.14, 0.38, 0.22), 0.18, 0.60, 0.04, 6.0),
    "floor": ((0.45, 0.47, 0.46), 0.10, 8.00, 0.30, 20.0),
    "wall": ((0.62, 0.66, 0.64), 0.05, 20.0, 0.05, 8.0),
    "equipment": ((0.55, 0.56, 0.58), 0.04, 5.00, 0.50, 40.0),
}


def _mat(name):
    """The shading parameters of a scene material (``_MAT``), or a ShadingError naming the missing one."""
    if name not in _MAT:
        raise ShadingError(f"no shading parameters for scene material {name!r}: add it to mreg.sim.shading._MAT "
                           f"(and to _SESSION_MAT for the per-session colours); known: {sorted(_MAT)}")
    return _MAT[name]


# Lookup tables indexed by material id + 1 (row 0: background / miss).
_NM = len(MATERIALS) + 1
_ALBEDO = np.array([[0.0, 0.0, 0.0]] + [_mat(m)[0] for m in MATERIALS], np.float32)  # (NM, 3)
_TEX_AMP = np.array([0.0] + [_mat(m)[1] for m in MATERIALS], np.float32)
_TEX_FREQ = np.array([1.0] + [1.0 / _mat(m)[2] for m in MATERIALS], np.float32)  # texels per mm
_KS = np.array([0.0] + [_mat(m)[3] for m in MATERIALS], np.float32)
_SHININESS = np.array([1.0] + [_mat(m)[4] for m in MATERIALS], np.float32)
# 1: wound tissue (blood anywhere); 2: bloody only near wound tissue in the image (the rim).
_BLOOD_CODE = np.array([0] + [1 if m in ("fat", "muscle", "remnant") else 2 if m in ("bone", "cartilage", "skin") else 0
                              for m in MATERIALS], np.uint8)
_BLOOD = np.array([0.38, 0.025, 0.03], np.float32)
_SPEC_Q = 8192  # bins of n.h in [0, 1] for the shininess lookup table
_CHUNK_PIXELS = 1 << 15  # pixels shaded per block
_GAMMA_Q = 4096  # bins of linear intensity in [0, 1] for the gamma lookup table


@functools.lru_cache(maxsize=None)
def _tiles():
    """Periodic value-noise tiles (TILE, TILE) float32: fine texture (unit std) and a low-frequency field in [0, 1]."""
    import cv2

    rng = np.random.default_rng(12345)

    def octave(cells):
        g = rng.standard_normal((cells, cells)).astype(np.float32)
        g = np.concatenate([g, g[:1]], 0)
        g = np.concatenate([g, g[:, :1]], 1)
        up = cv2.resize(g, (TILE + TILE // cells, TILE + TILE // cells), interpolation=cv2.INTER_CUBIC)
        off = TILE // cells // 2
        return up[off:off + TILE, off:off + TILE]

    fine = sum(octave(c) * a for c, a in ((8, 1.0), (16, 0.7), (32, 0.5), (64, 0.35), (128, 0.25)))
    fine = (fine - fine.mean()) / fine.std()
    low = sum(octave(c) * a for c, a in ((4, 1.0), (8, 0.5), (16, 0.25)))
    low = (low - low.min()) / (low.max() - low.min())
    return fine.astype(np.float32), low.astype(np.float32)


@functools.lru_cache(maxsize=None)
def _texture_table():
    """(NM * TILE * TILE,) float32: 1 + amplitude(material) * fine texture, row-major per material."""
    fine, _ = _tiles()
    return (1.0 + _TEX_AMP[:, None, None] * fine[None]).astype(np.float32).reshape(-1)


@functools.lru_cache(maxsize=None)
def _spec_table():
    """(NM * SPEC_Q,) float32: (n.h)^shininess(material) at n.h = q / (SPEC_Q - 1), one row per material."""
    x = np.linspace(0.0, 1.0, _SPEC_Q, dtype=np.float64)
    return (x[None, :] ** _SHININESS[:, None].astype(np.float64)).astype(np.float32).reshape(-1)


@functools.lru_cache(maxsize=None)
def _gamma_table():
    return (np.linspace(0.0, 1.0, _GAMMA_Q) ** (1 / 2.2) * 255.0).astype(np.float32)


_NOISE = {"bank": np.zeros(0, np.float32)}
_NOISE_SLACK = 1 << 20


def _noise_bank(n):
    """A fixed standard-normal float32 sequence of at least n + 2**20 values (grown on demand)."""
    bank = _NOISE["bank"]
    if len(bank) < n + _NOISE_SLACK:
        bank = np.random.default_rng(4321).standard_normal(n + _NOISE_SLACK, dtype=np.float32)
        _NOISE["bank"] = bank
    return bank


@functools.lru_cache(maxsize=4)
def _view_grid(fx, fy, cx, cy, W, H):
    """Cached per-view constants: xn (1, W), yn (H, 1) and the unit view vector V = -d/|d| planes (H, W)."""
    xn = ((np.arange(W) - cx) / fx).astype(np.float32)[None, :]
    yn = ((np.arange(H) - cy) / fy).astype(np.float32)[:, None]
    inv = (1.0 / np.sqrt(xn.astype(np.float64) ** 2 + yn.astype(np.float64) ** 2 + 1.0)).astype(np.float32)
    V = (-(xn * inv), -(yn * inv), -inv)
    bg = (0.035 + 0.03 * (1 - np.arange(H) / max(H - 1, 1))).astype(np.float32)[:, None]  # background gradient
    return xn, yn, V, bg


def _tile_index(a, b, freq):
    """Flat TILE x TILE texel index of surface coordinates a, b (mm) at ``freq`` texels per mm (intp: np.take's own type)."""
    i = np.multiply(a, freq).astype(np.intp)
    i &= TILE - 1
    i <<= 8
    j = np.multiply(b, freq).astype(np.intp)
    j &= TILE - 1
    i |= j
    return i


def _phong_lobe(ndh, m, spec_table):
    """(n.h)^shininess of table rows ``m`` (material id + 1) from ``_spec_table`` (nearest of _SPEC_Q bins); overwrites ndh."""
    ndh *= np.float32(_SPEC_Q - 1)
    ndh += np.float32(0.5)
    sq = ndh.astype(np.intp)
    np.clip(sq, 0, _SPEC_Q - 1, out=sq)
    sq += m * _SPEC_Q
    return np.take(spec_table, sq)


def _blinn_phong(Nx, Ny, Nz, Lx, Ly, Lz, V, m, spec_table):
    """(n.h)^shininess with the half vector h of the unit light direction L and view direction V (L overwritten)."""
    Lx += V[0]
    Ly += V[1]
    Lz += V[2]
    hn = Lx * Lx
    hn += Ly * Ly
    hn += Lz * Lz
    np.sqrt(hn, out=hn)
    hn += np.float32(1e-6)
    ndh = Nx * Lx
    ndh += Ny * Ly
    ndh += Nz * Lz
    ndh /= hn
    return _phong_lobe(ndh, m, spec_table)


def _check_render_out(render_out, light):
    """The SurgicalLight to shade with (default: by the camera), or ShadingError for a bad render_out or light."""
    for k in ("depth_mm", "normal_cam", "material", "hit", "K", "T_world_scene"):
        if k not in render_out:
            raise ShadingError(f"render_out lacks {k!r}: pass the dict returned by render_view")
    light = SurgicalLight() if light is None else light
    if not isinstance(light, SurgicalLight):
        raise ShadingError(f"light must be a SurgicalLight, got {type(light).__name__}")
    H, W = render_out["depth_mm"].shape
    K = np.asarray(render_out["K"], np.float64)
    if K.shape != (3, 3) or render_out["normal_cam"].shape != (H, W, 3) or render_out["material"].shape != (H, W):
        raise ShadingError(f"render_out arrays disagree: depth {render_out['depth_mm'].shape}, normal_cam "
                           f"{render_out['normal_cam'].shape}, material {render_out['material'].shape}, K {K.shape}")
    return light


@dataclasses.dataclass(frozen=True)
class _CaptureDraws:
    """shade_rgb's per-capture random draws, in the order drawn from ``default_rng(seed)``."""

    blood_offset_mm: np.ndarray  # (3,) float32: shift of the blood pattern in surface coordinates
    blood_threshold: np.float32  # low-frequency tile level above which there is blood
    gain: float  # global gain, 0.85-1.2
    white_balance: np.ndarray  # (3,) per-channel factor, 1 +- 0.06
    noise_offset: int  # start of the frame's noise in the fixed noise bank


def _draw_capture(seed):
    """The _CaptureDraws of ``seed``."""
    rng = np.random.default_rng(seed)
    off = rng.uniform(0, 1000, 3).astype(np.float32)
    thr = np.float32(rng.uniform(0.58, 0.72))
    gain = rng.uniform(0.85, 1.2)
    wb = 1.0 + rng.uniform(-0.06, 0.06, 3)
    return _CaptureDraws(off, thr, gain, wb, int(rng.integers(0, _NOISE_SLACK)))


def _blood_tile(threshold):
    """Flat (TILE * TILE,) float32 blood cover in [0, 1]: the low-frequency tile thresholded at ``threshold``, steep ramp."""
    _, low = _tiles()
    return np.clip((low - threshold) * np.float32(12.0), 0.0, 1.0).reshape(-1)


def _bloody_pixels(material_row, width_px):
    """(H, W) bool: where blood may be: wound tissue, and bone/cartilage/skin within ~1.2 % of the image width of it.

    ``material_row`` (H, W): material id + 1 (0: miss).
    """
    import cv2

    code = np.take(_BLOOD_CODE, material_row)
    tissue = (code == 1).view(np.uint8)
    rim_px = max(3, int(round(0.012 * width_px)))
    near = cv2.dilate(tissue, np.ones((2 * rim_px + 1, 2 * rim_px + 1), np.uint8))
    return tissue.view(bool) | ((code == 2) & near.view(bool))


@dataclasses.dataclass(frozen=True)
class _RgbView:
    """Per-view inputs of shade_rgb's pixel shading: the rendered arrays, the camera, the light and the capture's draws."""

    depth_mm: np.ndarray  # (H, W) float32
    normal_cam: np.ndarray  # (H, W, 3) float32
    normal_scene: np.ndarray | None  # (H, W, 3) float32, or None (then from normal_cam and R_scene_cam)
    hit: np.ndarray  # (H, W) bool
    material_row: np.ndarray  # (H, W) intp: material id + 1 (0: miss)
    bloody: np.ndarray  # (H, W) bool: _bloody_pixels
    xn: np.ndarray  # (1, W) float32 normalised image x
    yn: np.ndarray  # (H, 1) float32 normalised image y
    view_dir: tuple  # three (H, W) float32 planes of the unit direction towards the camera
    background: np.ndarray  # (H, 1) float32 background level
    R_scene_cam: np.ndarray  # (3, 3) float64
    t_scene_cam_mm: np.ndarray  # (3,) float64
    light: SurgicalLight
    light_cam_mm: np.ndarray  # (3,) light position, camera frame
    spot_axis_cam: np.ndarray  # (3,) unit spot axis, camera frame
    blood_offset_mm: np.ndarray  # (3,) float32
    blood_tile: np.ndarray  # _blood_tile
    channel_scale: tuple  # three float32: gain x white balance x (_GAMMA_Q - 1)
    tints: tuple  # three float32: the background's per-channel tint


_RGB_TINTS = (np.float32(1.0), np.float32(1.05), np.float32(1.1))


def _rgb_view(render_out, T_world_cam, light, draws):
    """The _RgbView of ``render_out`` (render_view's dict) seen from T_world_cam under ``light`` with ``draws``."""
    z_all = render_out["depth_mm"]
    H, W = z_all.shape
    K = np.asarray(render_out["K"], np.float64)
    xn, yn, V, bg = _view_grid(K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H)
    m_all = render_out["material"].astype(np.intp)
    m_all += 1  # table row; 0 = miss
    T_scene_cam = inverse(np.asarray(render_out["T_world_scene"], np.float64)) @ T_world_cam
    Lp, sd = _light_cam(light, T_world_cam)
    chan_scale = tuple(np.float32(draws.gain * draws.white_balance[c] * (_GAMMA_Q - 1)) for c in range(3))
    return _RgbView(z_all, render_out["normal_cam"], render_out.get("normal_scene"), render_out["hit"], m_all,
                    _bloody_pixels(m_all, W), xn, yn, V, bg, T_scene_cam[:3, :3], T_scene_cam[:3, 3], light, Lp, sd,
                    draws.blood_offset_mm, _blood_tile(draws.blood_threshold), chan_scale, _RGB_TINTS)


def _scene_coord_mm(view, i, xn, yn, z):
    """Scene-frame coordinate i (mm) of the surface points at depths z: z (R d)[i] + t[i], float32."""
    R, t = view.R_scene_cam, view.t_scene_cam_mm
    c = np.add(xn * np.float32(R[i, 0]), yn * np.float32(R[i, 1]) + np.float32(R[i, 2]))
    c *= z
    c += np.float32(t[i])
    return c


def _texture_coords_mm(view, px, xn, yn, z, N):
    """(a, b) float32 surface coordinates (mm) of pixels ``px``: the scene plane the normal faces most carries the texture."""
    if view.normal_scene is not None:
        Ns = view.normal_scene[px]
        ax, ay, az = np.abs(Ns[..., 0]), np.abs(Ns[..., 1]), np.abs(Ns[..., 2])
    else:
        R = view.R_scene_cam
        ax, ay, az = (np.abs(N[0] * np.float32(R[i, 0]) + N[1] * np.float32(R[i, 1]) + N[2] * np.float32(R[i, 2]))
                      for i in range(3))
    px_mm, py_mm, pz_mm = (_scene_coord_mm(view, i, xn, yn, z) for i in range(3))
    a = np.where(ax >= np.maximum(ay, az), py_mm, px_mm)
    b = np.where(az >= np.maximum(ax, ay), py_mm, pz_mm)
    return a, b


def _albedo_and_ks(view, px, m, a_mm, b_mm):
    """(albedo: three float32 channel arrays, ks) of pixels ``px``: textured material colour under the blood pattern.

    Albedo is the material colour times (1 + amplitude * texture); blood (thresholded low-frequency
    blobs where blood may be) blends it towards _BLOOD and makes the surface wetter (ks + 0.6).
    a_mm, b_mm (texture coordinates) are overwritten.
    """
    idx = _tile_index(a_mm, b_mm, np.take(_TEX_FREQ, m))
    idx += m << 16
    texmod = np.take(_texture_table(), idx)
    albedo = [np.take(_ALBEDO[:, c], m) * texmod for c in range(3)]
    a_mm += view.blood_offset_mm[0]
    b_mm += view.blood_offset_mm[1]
    blood = np.take(view.blood_tile, _tile_index(a_mm, b_mm, np.float32(1.0 / 1.6)))
    blood *= view.bloody[px]
    for c in range(3):
        albedo[c] += blood * (_BLOOD[c] - albedo[c])
    ks = np.take(_KS, m)
    ks += blood * np.float32(0.6)
    return albedo, ks


def _light_directions_cam(light_cam_mm, xn, yn, z):
    """(Lx, Ly, Lz, d2_mm2): unit directions from the surface points at depths z to the light, and their squared distances (+1e-6)."""
    f32 = np.float32
    Lx = f32(light_cam_mm[0]) - xn * z
    Ly = f32(light_cam_mm[1]) - yn * z
    Lz = f32(light_cam_mm[2]) - z
    d2 = Lx * Lx
    d2 += Ly * Ly
    d2 += Lz * Lz
    d2 += f32(1e-6)
    inv_d = 1.0 / np.sqrt(d2)
    Lx *= inv_d
    Ly *= inv_d
    Lz *= inv_d
    return Lx, Ly, Lz, d2


def _spot_irradiance(light, spot_axis_cam, Lx, Ly, Lz, d2_mm2):
    """Irradiance factor of the spot: smoothstep of the cosine to its axis between the outer and inner cone, times
    the inverse-square falloff (1 at reference_mm, capped at 4) and the intensity. d2_mm2 is overwritten."""
    f32 = np.float32
    sd = spot_axis_cam
    ci, co = np.cos(np.radians(light.inner_deg)), np.cos(np.radians(light.outer_deg))
    s = Lx * f32(-sd[0] / (ci - co))
    s += Ly * f32(-sd[1] / (ci - co))
    s += Lz * f32(-sd[2] / (ci - co))
    s -= f32(co / (ci - co))
    np.clip(s, 0.0, 1.0, out=s)
    E = s * s
    s *= f32(-2.0)
    s += f32(3.0)
    E *= s
    q = np.divide(f32(light.reference_mm ** 2), d2_mm2, out=d2_mm2)
    np.minimum(q, f32(4.0), out=q)
    E *= q
    E *= f32(light.intensity)
    return E


def _shade_span_linear(view, r0, r1, c0, c1):
    """Linear RGB (r1 - r0, c1 - c0, 3) float32, in gamma-table units, of the pixels in rows r0:r1, columns c0:c1."""
    px = np.s_[r0:r1, c0:c1]
    z = view.depth_mm[px]
    xn, yn, V = view.xn[:, c0:c1], view.yn[r0:r1], [v[px] for v in view.view_dir]
    m = view.material_row[px]
    N = view.normal_cam[px]
    Nx, Ny, Nz = N[..., 0], N[..., 1], N[..., 2]
    a, b = _texture_coords_mm(view, px, xn, yn, z, (Nx, Ny, Nz))
    albedo, ks = _albedo_and_ks(view, px, m, a, b)
    Lx, Ly, Lz, d2 = _light_directions_cam(view.light_cam_mm, xn, yn, z)
    E = _spot_irradiance(view.light, view.spot_axis_cam, Lx, Ly, Lz, d2)
    ndl = Nx * Lx
    ndl += Ny * Ly
    ndl += Nz * Lz
    np.maximum(ndl, 0.0, out=ndl)
    spec = _blinn_phong(Nx, Ny, Nz, Lx, Ly, Lz, V, m, _spec_table())
    spec *= ks
    spec *= E
    spec *= ndl > 0
    E *= ndl
    E += np.float32(view.light.ambient)  # diffuse + ambient factor
    # Gain and white balance fold into the gamma table's index.
    miss = ~view.hit[px]
    lin = np.empty(z.shape + (3,), np.float32)
    for c in range(3):
        ch = lin[..., c]
        np.multiply(albedo[c], E, out=ch)
        ch += spec
        np.copyto(ch, view.background[r0:r1] * view.tints[c], where=miss)  # background: dim theatre, slight vertical gradient
        ch *= view.channel_scale[c]
    return lin


def _sensor_rows_uint8(view, noise, sigma_lut, r0, r1):
    """(r1 - r0, W, 3) uint8 image rows r0:r1: gamma of the linear RGB plus read and shot noise (``noise`` (H, W, 3)).

    Only the columns between the block's first and last hit are shaded; outside them every pixel
    is background, one gamma-table entry per row and channel (the same arithmetic as a miss
    inside the span), plus the sensor noise.
    """
    import cv2

    lut = _gamma_table()
    W = view.depth_mm.shape[1]
    c0, c1 = hit_column_span(view.hit[r0:r1])
    n = r1 - r0
    noise_b = noise[r0:r1]
    img = np.empty((n, W, 3), np.float32)
    if c1 - c0 < W:
        lin_bg = view.background[r0:r1, :, None] * np.array(view.tints, np.float32)
        lin_bg *= np.array(view.channel_scale, np.float32)
        lin_bg += np.float32(0.5)
        gi = lin_bg.astype(np.intp)
        lut_bg, sig_bg = np.take(lut, gi, mode="clip"), np.take(sigma_lut, gi, mode="clip")
        for cs in (np.s_[:, :c0], np.s_[:, c1:]):
            np.multiply(sig_bg, noise_b[cs], out=img[cs])
            img[cs] += lut_bg
    if c1 > c0:
        lin = _shade_span_linear(view, r0, r1, c0, c1)
        lin += np.float32(0.5)
        gi = lin.astype(np.intp)
        sig = np.take(sigma_lut, gi, mode="clip")
        sig *= noise_b[:, c0:c1]
        sig += np.take(lut, gi, mode="clip")
        img[:, c0:c1] = sig
    return cv2.add(img.reshape(n, W * 3), 0.0, dtype=cv2.CV_8U).reshape(n, W, 3)


def shade_rgb(render_out, T_world_cam=None, *, light=None, seed=0, noise_dn=2.0):
    """RGB image (H, W, 3) uint8 of a rendered view under a surgical spot light.

    ``render_out`` is ``render_view``'s dict (depth_mm, normal_cam, material, hit, K,
    T_world_scene; normal_scene is used when present). ``T_world_cam`` (defaults to
    render_out's) places a world-fixed light; ``light`` a SurgicalLight (default: the surgical
    light by the camera); ``seed`` sets the blood pattern, global gain (0.85-1.2), white
    balance (+-6 % per channel) and the sensor noise (``noise_dn`` std in 8-bit levels, plus
    shot noise 0.08 sqrt(level)).
    """
    light = _check_render_out(render_out, light)
    T_world_cam = np.asarray(render_out["T_world_cam"] if T_world_cam is None else T_world_cam, np.float64)
    H, W = render_out["depth_mm"].shape
    draws = _draw_capture(seed)
    sigma_lut = (np.float32(noise_dn) + np.float32(0.08) * np.sqrt(_gamma_table())).astype(np.float32)
    noise = _noise_bank(H * W * 3)[draws.noise_offset:draws.noise_offset + H * W * 3].reshape(H, W, 3)
    view = _rgb_view(render_out, T_world_cam, light, draws)
    out = np.empty((H, W, 3), np.uint8)
    rows = max(8, _CHUNK_PIXELS // max(W, 1))  # row blocks small enough for the temporaries to stay in cache
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        out[r0:r1] = _sensor_rows_uint8(view, noise, sigma_lut, r0, r1)
    return out


# --------------------------------------------------------------------------- per-session colour (c.colour)

# Per material, linear RGB albedo of fresh-frozen and of embalmed tissue (a session lies between, by
# ``embalmed``); materials not listed keep their _MAT albedo. Cartilage runs from yellow-white to grey by
# its own draw (``cartilage_grey``), skin tone by a brightness draw.
_SESSION_MAT = {
    "bone": ((0.80, 0.71, 0.50), (0.48, 0.45, 0.40)),
    "cartilage": ((0.84, 0.79, 0.63), (0.58, 0.58, 0.58)),
    "skin": ((0.74, 0.50, 0.36), (0.58, 0.49, 0.42)),
    "fat": ((0.88, 0.72, 0.34), (0.66, 0.60, 0.46)),
    "muscle": ((0.55, 0.11, 0.10), (0.40, 0.25, 0.21)),
    "remnant": ((0.70, 0.30, 0.26), (0.50, 0.40, 0.34)),
}
_BONE_PINK = (0.80, 0.52, 0.46)  # the hue fresh bone takes from marrow and blood (bone_pink_range mixes it in)
_BLOOD_FRESH, _BLOOD_DARK, _BLOOD_EMBALMED = (0.42, 0.03, 0.03), (0.22, 0.03, 0.025), (0.26, 0.09, 0.05)
_BONE_CLASS, _SOFT_CLASS = ("bone", "cartilage"), ("skin", "fat", "muscle", "remnant")
_BLOOD_MATERIALS = ("bone", "cartilage", "fat", "muscle", "remnant")
_BLOOD_TEXELS_PER_MM = 1.0 / 0.8  # blood films: blobs of 10-50 mm


@dataclasses.dataclass(frozen=True)
class SessionColour:
    """The colour camera's view of one capture session (drawn by ``draw_session_colour``; tuples, so picklable).

    ``albedo``: linear RGB per scene material (``MATERIALS`` order); ``ks_scale`` scales every
    specular coefficient (wet fresh tissue to dry embalmed); ``tex_offset_mm`` shifts the
    texture tiles (a pattern of its own per session); blood films cover ``blood_cover`` of the
    bone (``blood_rgb``, ``blood_offset_mm``); bone and soft tissue blend over ``margin_mm``;
    ``lights``: SurgicalLight (world-fixed operating lights, then the camera-side light if any);
    ``ambient``: room light; auto exposure to ``exposure_target`` (mean linear brightness of the
    metered centre) with per-frame drift; white balance gains ``white_balance`` (R, G, B) with
    per-frame drift; optical blur ``blur_px`` (Gaussian sigma at 640 px width); ``noise_dn``;
    ``chroma_subsampling``: the YUYV 4:2:2 stream (``yuyv_round_trip``).
    """

    session: int
    embalmed: float
    albedo: tuple
    ks_scale: float
    tex_offset_mm: tuple
    blood_cover: float
    blood_rgb: tuple
    blood_offset_mm: tuple
    margin_mm: float
    lights: tuple
    ambient: float
    exposure_target: float
    exposure_drift: float
    white_balance: tuple
    white_balance_drift: float
    blur_px: float
    noise_dn: float
    chroma_subsampling: bool = True
    smooth_normals: bool = True
    shadows: bool = True
    shadow_step_px: int = 2


def _range(pair, name):
    lo, hi = (float(v) for v in pair)
    if not hi >= lo:
        raise ShadingError(f"colour.{name}: range ({lo}, {hi}) must have low <= high")
    return lo, hi


def draw_session_colour(cfg_colour, seed, session, target_world, up_world):
    """SessionColour of capture session ``session`` from config block ``c.colour`` (None when disabled).

    Draws from its own stream ``default_rng([seed, session, 182])``. The operating lights stand
    ``light_distance_mm_range`` from ``target_world`` (the knee, world frame, mm), tilted
    ``light_tilt_deg_range`` from ``up_world`` (away from the table) at a random azimuth, aimed at
    the knee within 40 mm; one main light (intensity 1) and a second of 0.4-1.
    """
    c = cfg_colour
    if not bool(c.enabled):
        return None
    rng = np.random.default_rng([int(seed), int(session), 182])
    u = lambda pair, name: rng.uniform(*_range(pair, name))  # noqa: E731
    embalmed = u(c.embalmed_range, "embalmed_range")
    grey = float(np.clip(u(c.cartilage_grey_range, "cartilage_grey_range") * 0.75 + 0.25 * embalmed, 0.0, 1.0))
    jit = float(c.albedo_jitter)
    pink = u(c.bone_pink_range, "bone_pink_range")
    albedo = []
    for m in MATERIALS:
        base = np.asarray(_mat(m)[0], float)
        if m in _SESSION_MAT:
            fresh, emb = (np.asarray(v, float) for v in _SESSION_MAT[m])
            base = fresh + (grey if m == "cartilage" else embalmed) * (emb - fresh)
        rgb = base * np.exp(rng.normal(0.0, 0.5 * jit, 3) + rng.normal(0.0, jit))  # hue (half) and brightness
        if m == "skin":
            rgb = rgb * rng.uniform(0.55, 1.1)  # skin tone
        if m == "bone":  # marrow and soaked-in blood tint fresh bone pink, not once embalmed
            rgb = rgb + pink * (1.0 - embalmed) * (np.asarray(_BONE_PINK) * rgb.max() / max(_BONE_PINK) - rgb)
        albedo.append(tuple(float(x) for x in np.clip(rgb, 0.02, 0.95)))
    dark = rng.uniform(0.0, 1.0)
    blood = np.asarray(_BLOOD_FRESH) + dark * (np.asarray(_BLOOD_DARK) - _BLOOD_FRESH)
    blood = blood + embalmed * (np.asarray(_BLOOD_EMBALMED) - blood)
    blood_cover = u(c.blood_cover_range, "blood_cover_range")
    margin = u(c.margin_mm_range, "margin_mm_range")
    n_lo, n_hi = (int(v) for v in c.n_lights_range)
    if not 0 <= n_lo <= n_hi:
        raise ShadingError(f"colour.n_lights_range must be 0 <= low <= high, got {tuple(c.n_lights_range)}")
    target = np.asarray(target_world, float).reshape(3)
    up = np.asarray(up_world, float).reshape(3)
    up = up / np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    lights = []
    for k in range(int(rng.integers(n_lo, n_hi + 1))):
        dist = u(c.light_distance_mm_range, "light_distance_mm_range")
        tilt = np.radians(u(c.light_tilt_deg_range, "light_tilt_deg_range"))
        az = rng.uniform(0.0, 2 * np.pi)
        d = np.cos(tilt) * up + np.sin(tilt) * (np.cos(az) * e1 + np.sin(az) * e2)
        aim = target + rng.normal(0.0, 20.0, 3)
        inner = rng.uniform(5.0, 9.0)
        lights.append(SurgicalLight(position_world=tuple(float(x) for x in target + dist * d),
                                    aim_world=tuple(float(x) for x in aim), intensity=1.0 if k == 0 else rng.uniform(0.4, 1.0),
                                    inner_deg=inner, outer_deg=inner + rng.uniform(6.0, 14.0), reference_mm=dist,
                                    ambient=0.0, shadow_residual=u(c.shadow_residual_range, "shadow_residual_range")))
    if rng.uniform() < float(c.camera_light_probability):
        lights.append(SurgicalLight(intensity=rng.uniform(0.2, 0.6), ambient=0.0))
    wb_r = float(c.white_balance_range)
    wb = (1.0 + rng.uniform(-wb_r, wb_r), 1.0, 1.0 + rng.uniform(-wb_r, wb_r))
    return SessionColour(
        session=int(session), embalmed=float(embalmed), albedo=tuple(albedo), ks_scale=float(1.0 - 0.6 * embalmed),
        tex_offset_mm=tuple(float(x) for x in rng.uniform(0.0, 1000.0, 3)), blood_cover=float(blood_cover),
        blood_rgb=tuple(float(x) for x in blood), blood_offset_mm=tuple(float(x) for x in rng.uniform(0.0, 1000.0, 2)),
        margin_mm=float(margin), lights=tuple(lights), ambient=u(c.ambient_range, "ambient_range"),
        exposure_target=u(c.exposure_target_range, "exposure_target_range"), exposure_drift=float(c.exposure_drift),
        white_balance=tuple(float(x) for x in wb), white_balance_drift=float(c.white_balance_drift),
        blur_px=u(c.blur_px_range, "blur_px_range"), noise_dn=float(c.noise_dn), chroma_subsampling=bool(c.yuyv),
        smooth_normals=bool(c.smooth_normals), shadows=bool(c.shadows), shadow_step_px=int(c.shadow_step_px))


def render_fields(colour):
    """The render_view fields the shader needs for a session (``colour`` a SessionColour or None)."""
    base = ("normal_cam", "normal_scene", "material", "label")
    if colour is None:
        return base
    return base + (("normal_smooth_cam",) if colour.smooth_normals else ()) + ("contact_mm", "contact_material")


@functools.lru_cache(maxsize=None)
def _material_ids(names):
    return np.array([m in names for m in ("",) + MATERIALS], bool)


def _light_cam(light, T_world_cam):
    """(position (3,), unit spot axis (3,)) of a SurgicalLight in the camera frame.

    A world-fixed light without ``aim_world`` is aimed at the camera centre.
    """
    if light.position_world is not None:
        T_cam_world = inverse(T_world_cam)
        Lp = T_cam_world[:3, :3] @ np.asarray(light.position_world, float) + T_cam_world[:3, 3]
        aim_world = light.aim_world if light.aim_world is not None else T_world_cam[:3, 3]
        La = T_cam_world[:3, :3] @ np.asarray(aim_world, float) + T_cam_world[:3, 3]
    else:
        Lp, La = np.asarray(light.position_cam, float), np.asarray(light.aim_cam, float)
    return Lp, (La - Lp) / np.linalg.norm(La - Lp)


def _shadow_map(raycaster, T_world_cam, Lp, z_all, hit_all, xn, yn, step):
    """(H, W) float32 in [0, 1]: the fraction of the light ``Lp`` (camera frame) reaching each pixel's surface.

    Shadow rays (``render.blocked_segments``, light -> point, 1.5 mm short of it) on the lattice
    of every ``2 step``-th pixel, then on the ``step`` lattice only inside cells whose four
    corners disagree (a shadow edge or a silhouette; uniform cells are filled), bilinearly
    interpolated between (the soft edge of a large operating light).
    """
    import cv2

    from mreg.sim.render import blocked_segments

    H, W = z_all.shape

    def cast(v, u):
        """1 - blocked (float32) at pixels (v, u); 1 at misses."""
        out = np.ones(len(v), np.float32)
        h = hit_all[v, u]
        if h.any():
            vv, uu = v[h], u[h]
            z = z_all[vv, uu]
            out[h] = ~blocked_segments(raycaster, T_world_cam, Lp, (xn[0, uu] * z, yn[vv, 0] * z, z), tol_mm=1.5)
        return out

    S = 2 * step
    vc, uc = np.arange(0, H, S), np.arange(0, W, S)
    gv, gu = np.meshgrid(vc, uc, indexing="ij")
    coarse = cast(gv.reshape(-1), gu.reshape(-1)).reshape(gv.shape)
    # the step lattice: (2 nv - 1, 2 nu - 1) points, even ones are the coarse samples
    nv, nu = coarse.shape
    fine = np.zeros((2 * nv - 1, 2 * nu - 1), np.float32)
    fine[::2, ::2] = coarse
    lo = np.minimum(np.minimum(coarse[:-1, :-1], coarse[1:, :-1]), np.minimum(coarse[:-1, 1:], coarse[1:, 1:]))
    hi = np.maximum(np.maximum(coarse[:-1, :-1], coarse[1:, :-1]), np.maximum(coarse[:-1, 1:], coarse[1:, 1:]))
    mixed = np.zeros(fine.shape, bool)  # odd points of a cell whose corners disagree
    cell = lo != hi
    for dv, du in ((0, 1), (1, 0), (1, 1)):
        mixed[dv::2, du::2][:cell.shape[0] + (dv == 0), :cell.shape[1] + (du == 0)] = _cells_touching(cell, dv, du)
    # uniform cells: interpolate the coarse samples (they agree, so any of them)
    up = cv2.resize(coarse, (2 * nu - 1, 2 * nv - 1), interpolation=cv2.INTER_LINEAR)
    odd = np.ones(fine.shape, bool)
    odd[::2, ::2] = False
    fill = odd & ~mixed
    fine[fill] = up[fill]
    pv, pu = np.nonzero(mixed)
    fv, fu = pv * step, pu * step
    inside = (fv < H) & (fu < W)
    vals = np.ones(len(pv), np.float32)
    vals[inside] = cast(fv[inside], fu[inside])
    fine[pv, pu] = vals
    # bilinear from the step lattice (pixel k * step) onto every pixel
    ys = np.minimum(np.arange(H, dtype=np.float32) / step, fine.shape[0] - 1)
    xs = np.minimum(np.arange(W, dtype=np.float32) / step, fine.shape[1] - 1)
    mx, my = np.meshgrid(xs, ys)
    return cv2.remap(fine, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _cells_touching(cell, dv, du):
    """Which odd lattice points of kind (dv, du) lie in or on a flagged cell (cell (i, j) spans points 2i..2i+2)."""
    nci, ncj = cell.shape
    if (dv, du) == (1, 1):  # cell centres
        return cell
    if (dv, du) == (0, 1):  # on horizontal cell edges: rows 0..nci, between columns j, j+1
        out = np.zeros((nci + 1, ncj), bool)
        out[:-1] |= cell
        out[1:] |= cell
        return out
    out = np.zeros((nci, ncj + 1), bool)  # (1, 0): on vertical cell edges
    out[:, :-1] |= cell
    out[:, 1:] |= cell
    return out


def shade_session(render_out, T_world_cam, colour, *, raycaster=None, frame_seed=0):
    """RGB image (H, W, 3) uint8 of a rendered view as a capture session's colour camera sees it.

    ``render_out``: ``render_view``'s dict with ``render_fields(colour)``; ``colour`` a
    SessionColour; ``raycaster`` the scene posed as rendered (for the shadow rays; needed when
    ``colour.shadows``); ``frame_seed`` sets the frame's sensor noise and its exposure and white
    balance drift. Lambert + Blinn-Phong under each of ``colour.lights`` (spot cone,
    inverse-square falloff, cast shadows) plus ambient; albedo from the session's tissue colours,
    blended over ``margin_mm`` towards the nearest surface of the other tissue class
    (bone <-> soft tissue: ``contact_mm``, ``contact_material``; the shading too:
    ``_blend_contact_zone``), textured and under
    surface-fixed blood films; optical blur, auto exposure (a gain that brings the metered centre
    to the target: only highlights clip), white balance, gamma 2.2, read and shot noise, and the
    YUYV stream's shared chroma of pixel pairs.
    """
    import cv2

    if not isinstance(colour, SessionColour):
        raise ShadingError(f"colour must be a SessionColour, got {type(colour).__name__}")
    for k in ("depth_mm", "normal_cam", "normal_scene", "material", "hit", "K", "T_world_scene", "contact_mm",
              "contact_material") + \
            (("normal_smooth_cam",) if colour.smooth_normals else ()):
        if k not in render_out:
            raise ShadingError(f"render_out lacks {k!r}: render with fields=shading.render_fields(colour)")
    if colour.shadows and raycaster is None:
        raise ShadingError("shade_session with colour.shadows needs the scene's raycaster (shadow rays)")
    if len(colour.albedo) != len(MATERIALS):
        raise ShadingError(f"colour.albedo has {len(colour.albedo)} materials, the scene {len(MATERIALS)}")
    f32 = np.float32
    T_world_cam = np.asarray(T_world_cam, np.float64)
    z_all, hit_all = render_out["depth_mm"], render_out["hit"]
    H, W = z_all.shape
    K = np.asarray(render_out["K"], np.float64)
    rng = np.random.default_rng([int(frame_seed), int(colour.session), 183])
    gain_drift = float(np.exp(rng.normal(0.0, colour.exposure_drift)))
    wb = np.asarray(colour.white_balance) * np.exp(rng.normal(0.0, colour.white_balance_drift, 3) * [1.0, 0.0, 1.0])
    noise_off = int(rng.integers(0, _NOISE_SLACK))
    noise = _noise_bank(H * W * 3)[noise_off:noise_off + H * W * 3].reshape(H, W, 3)
    xn_all, yn_all, V_all, bg_all = _view_grid(K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H)
    albedo_tab = np.array([[0.0, 0.0, 0.0]] + [list(a) for a in colour.albedo], np.float32)  # (NM, 3)
    ks_tab = (_KS * f32(colour.ks_scale)).astype(np.float32)
    _, low = _tiles()
    thr = f32(np.quantile(low, 1.0 - colour.blood_cover)) if colour.blood_cover > 0 else f32(2.0)
    blood_tile = (np.clip((low - thr) * f32(10.0), 0.0, 1.0) * f32(0.9)).reshape(-1)
    blood_ok = _material_ids(_BLOOD_MATERIALS)
    blood_rgb = [f32(x) for x in colour.blood_rgb]
    tex_table, spec_table = _texture_table(), _spec_table()
    T_scene_cam = inverse(np.asarray(render_out["T_world_scene"], np.float64)) @ T_world_cam
    R, t = T_scene_cam[:3, :3], T_scene_cam[:3, 3] + np.asarray(colour.tex_offset_mm)
    m_all = render_out["material"].astype(np.intp)
    m_all += 1
    N_all = render_out["normal_smooth_cam"] if colour.smooth_normals else render_out["normal_cam"]
    lights = []
    for light in colour.lights:
        Lp, sd = _light_cam(light, T_world_cam)
        shadow = None
        if colour.shadows and light.position_world is not None:
            shadow = _shadow_map(raycaster, T_world_cam, Lp, z_all, hit_all, xn_all, yn_all, max(1, colour.shadow_step_px))
            if light.shadow_residual > 0:
                shadow *= np.float32(1.0 - light.shadow_residual)
                shadow += np.float32(light.shadow_residual)
        ci, co = np.cos(np.radians(light.inner_deg)), np.cos(np.radians(light.outer_deg))
        lights.append((Lp, sd, ci, co, light, shadow))
    margin = f32(max(colour.margin_mm, 1e-3))
    lin_all = np.empty((H, W, 3), np.float32)
    tints = (f32(1.0), f32(1.05), f32(1.1))

    def shade_span(r0, r1, c0, c1):
        px_ = np.s_[r0:r1, c0:c1]
        z = z_all[px_]
        xn, yn, V = xn_all[:, c0:c1], yn_all[r0:r1], [v[px_] for v in V_all]
        m = m_all[px_]
        N = N_all[px_]
        Nx, Ny, Nz = (np.ascontiguousarray(N[..., i]) for i in range(3))
        Ns = render_out["normal_scene"][px_]
        ax, ay, az = np.abs(Ns[..., 0]), np.abs(Ns[..., 1]), np.abs(Ns[..., 2])
        p = []
        for i in range(3):
            c = np.add(xn * f32(R[i, 0]), yn * f32(R[i, 1]) + f32(R[i, 2]))
            c *= z
            c += f32(t[i])
            p.append(c)
        a = np.where(ax >= np.maximum(ay, az), p[1], p[0])
        b = np.where(az >= np.maximum(ax, ay), p[1], p[2])
        idx = _tile_index(a, b, np.take(_TEX_FREQ, m))
        idx += m << 16
        texmod = np.take(tex_table, idx)
        # Contact blend: w = 0.5 (1 - smoothstep(d / margin)), towards the other tissue class's colour.
        d = render_out["contact_mm"][px_] / margin
        np.clip(d, 0.0, 1.0, out=d)
        w = d * d * (f32(3.0) - f32(2.0) * d)
        w = f32(0.5) - f32(0.5) * w
        mo = render_out["contact_material"][px_].astype(np.intp)
        mo += 1
        np.copyto(mo, m, where=mo == 0)  # no other class near: itself
        albedo = []
        for ch in range(3):
            own = np.take(albedo_tab[:, ch], m)
            own += w * (np.take(albedo_tab[:, ch], mo) - own)
            own *= texmod
            albedo.append(own)
        ks = np.take(ks_tab, m)
        ks += w * (np.take(ks_tab, mo) - ks)
        # Blood films, fixed to the surface.
        a += f32(colour.blood_offset_mm[0])
        b += f32(colour.blood_offset_mm[1])
        blood = np.take(blood_tile, _tile_index(a, b, f32(_BLOOD_TEXELS_PER_MM)))
        blood *= np.take(blood_ok, m)
        for ch in range(3):
            albedo[ch] += blood * (blood_rgb[ch] - albedo[ch])
        ks += blood * f32(0.5 * colour.ks_scale)
        E_all = np.full(z.shape, f32(colour.ambient), np.float32)
        spec_all = np.zeros(z.shape, np.float32)
        for Lp, sd, ci, co, light, shadow in lights:
            Lx = xn * z
            np.subtract(f32(Lp[0]), Lx, out=Lx)
            Ly = yn * z
            np.subtract(f32(Lp[1]), Ly, out=Ly)
            Lz = np.subtract(f32(Lp[2]), z)
            d2 = Lx * Lx
            d2 += Ly * Ly
            d2 += Lz * Lz
            d2 += f32(1e-6)
            inv_d = np.sqrt(d2)
            np.divide(f32(1.0), inv_d, out=inv_d)
            Lx *= inv_d
            Ly *= inv_d
            Lz *= inv_d
            # spot: smoothstep of the cosine to the spot axis between the outer and the inner cone
            sc = f32(1.0 / (ci - co))
            E = Lx * f32(-sd[0] * sc)
            E += Ly * f32(-sd[1] * sc)
            E += Lz * f32(-sd[2] * sc)
            E -= f32(co * sc)
            np.clip(E, 0.0, 1.0, out=E)
            np.multiply(E, E, out=inv_d)
            E *= f32(-2.0)
            E += f32(3.0)
            E *= inv_d
            q = np.divide(f32(light.reference_mm ** 2), d2, out=d2)  # inverse square, 1 at reference_mm, capped at 4
            np.minimum(q, f32(4.0), out=q)
            q *= f32(light.intensity)
            E *= q
            if shadow is not None:
                E *= shadow[px_]
            ndl = Nx * Lx
            ndl += Ny * Ly
            ndl += Nz * Lz
            np.maximum(ndl, 0.0, out=ndl)
            spec = _blinn_phong(Nx, Ny, Nz, Lx, Ly, Lz, V, m, spec_table)
            spec *= E
            spec *= ndl > 0
            spec_all += spec
            E *= ndl
            E_all += E
        spec_all *= ks
        miss = ~hit_all[px_]
        out = lin_all[px_]
        for ch in range(3):
            o = out[..., ch]
            np.multiply(albedo[ch], E_all, out=o)
            o += spec_all
            np.copyto(o, bg_all[r0:r1] * tints[ch], where=miss)

    rows = max(8, _CHUNK_PIXELS // max(W, 1))
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        c0, c1 = hit_column_span(hit_all[r0:r1])
        for ch in range(3):
            lin_all[r0:r1, :c0, ch] = bg_all[r0:r1] * tints[ch]
            lin_all[r0:r1, c1:, ch] = bg_all[r0:r1] * tints[ch]
        if c1 > c0:
            shade_span(r0, r1, c0, c1)
    _blend_contact_zone(lin_all, render_out["contact_mm"], z_all, hit_all, colour.margin_mm, K[0, 0])
    # Optics (before the sensor clips), then auto exposure on a centre-weighted window.
    sigma = float(colour.blur_px) * W / 640.0
    if sigma > 0.05:
        cv2.GaussianBlur(lin_all, (0, 0), sigma, dst=lin_all, borderType=cv2.BORDER_REPLICATE)
    win = lin_all[H // 4:3 * H // 4:2, W // 4:3 * W // 4:2]
    lum = float(np.mean(win @ np.array([0.2126, 0.7152, 0.0722], np.float32)))
    gain = float(np.clip(colour.exposure_target / max(lum, 1e-6), 0.01, 100.0)) * gain_drift  # exposure time x gain
    scale = (gain * wb * (_GAMMA_Q - 1)).astype(np.float32)
    lut = _gamma_table()
    sigma_lut = (f32(colour.noise_dn) + f32(0.08) * np.sqrt(lut)).astype(np.float32)
    out = np.empty((H, W, 3), np.uint8)
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        lin = lin_all[r0:r1] * scale
        lin += f32(0.5)
        gi = lin.astype(np.intp)
        sig = np.take(sigma_lut, gi, mode="clip")
        sig *= noise[r0:r1]
        sig += np.take(lut, gi, mode="clip")
        out[r0:r1] = cv2.add(sig.reshape(r1 - r0, W * 3), 0.0, dtype=cv2.CV_8U).reshape(r1 - r0, W, 3)
    if colour.chroma_subsampling:
        out = yuyv_round_trip(out)
    return out


def _blend_contact_zone(lin, contact_mm, depth_mm, hit, margin_mm, fx):
    """Blend the radiance ``lin`` (H, W, 3, in place) with its blur where bone and soft tissue meet.

    The twin's tissue meets the bone at a sharp crease; real tissue meets it over a rounded
    fillet ``margin_mm`` wide whose shading turns gradually. Within the contact zone
    (``contact_mm`` < margin) the image is mixed with a Gaussian blur of sigma margin / 3 (mm, at
    the zone's median depth, in pixels through ``fx``) by 1 - smoothstep(contact_mm / margin).
    """
    import cv2

    near = hit & (contact_mm < margin_mm)
    if not near.any():
        return
    sigma_px = margin_mm / 3.0 * fx / float(np.median(depth_mm[near]))
    d = np.clip(contact_mm / np.float32(margin_mm), 0.0, 1.0)
    w = np.float32(1.0) - d * d * (np.float32(3.0) - np.float32(2.0) * d)
    w *= near
    rows = np.flatnonzero(near.any(1))
    cols = np.flatnonzero(near.any(0))
    pad = int(np.ceil(3 * sigma_px)) + 1
    r0, r1 = max(0, rows[0] - pad), min(lin.shape[0], rows[-1] + pad + 1)
    c0, c1 = max(0, cols[0] - pad), min(lin.shape[1], cols[-1] + pad + 1)
    box = lin[r0:r1, c0:c1]
    blurred = cv2.GaussianBlur(box, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
    blurred -= box
    blurred *= w[r0:r1, c0:c1, None]
    box += blurred


def yuyv_round_trip(rgb):
    """(H, W, 3) uint8 RGB as a YUYV (4:2:2) stream delivers it once converted back to RGB8.

    The D415's colour camera sends YUYV: one luma per pixel, one chroma pair (Cb, Cr, BT.601)
    per two horizontally adjacent pixels (their mean here), which the host's conversion to RGB8
    gives both pixels: colour edges are two pixels wide horizontally, brightness edges stay sharp.
    """
    import cv2

    ycc = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YCrCb)
    W2 = ycc.shape[1] // 2 * 2
    pair = ycc[:, :W2, 1:].reshape(ycc.shape[0], W2 // 2, 2, 2).astype(np.uint16)
    mean = ((pair[:, :, 0] + pair[:, :, 1] + 1) >> 1).astype(np.uint8)  # (H, W/2, 2)
    ycc[:, :W2, 1:] = np.repeat(mean, 2, axis=1)
    return cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)


def colour_edge_ratio(rgb, label, label_id=1):
    """Median colour jump across the edge of class ``label_id`` over the median jump inside it.

    Jumps: Euclidean RGB distance (8-bit levels) between 4-neighbour pixel pairs; across the
    edge, pairs with one pixel of the class and one not (any other label); inside, pairs with
    both of the class. ``label_id`` 1: the femur (io.frames.LABELS). NaN when either set of pairs
    is empty. A colour step at the label edge gives 6-20; the twin's target is <= 3 (issue 18).
    """
    rgb = np.asarray(rgb, np.float32)
    f = np.asarray(label) == int(label_id)
    if rgb.shape[:2] != f.shape or rgb.ndim != 3:
        raise ShadingError(f"colour_edge_ratio: rgb {rgb.shape} and label {f.shape} disagree")
    across, inside = [], []
    for a, b, fa, fb in ((rgb[:, 1:], rgb[:, :-1], f[:, 1:], f[:, :-1]), (rgb[1:], rgb[:-1], f[1:], f[:-1])):
        d = np.sqrt(((a - b) ** 2).sum(-1))
        across.append(d[fa != fb])
        inside.append(d[fa & fb])
    across, inside = np.concatenate(across), np.concatenate(inside)
    if not len(across) or not len(inside):
        return float("nan")
    return float(np.median(across) / max(float(np.median(inside)), 1e-6))
