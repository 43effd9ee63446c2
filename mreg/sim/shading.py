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

from mreg.sim.blocks import hit_column_span
from mreg.sim.scene import MATERIALS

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
# Lookup tables indexed by material id + 1 (row 0: background / miss).
_NM = len(MATERIALS) + 1
_ALBEDO = np.array([[0.0, 0.0, 0.0]] + [_MAT[m][0] for m in MATERIALS], np.float32)  # (NM, 3)
_TEX_AMP = np.array([0.0] + [_MAT[m][1] for m in MATERIALS], np.float32)
_TEX_FREQ = np.array([1.0] + [1.0 / _MAT[m][2] for m in MATERIALS], np.float32)  # texels per mm
_KS = np.array([0.0] + [_MAT[m][3] for m in MATERIALS], np.float32)
_SHININESS = np.array([1.0] + [_MAT[m][4] for m in MATERIALS], np.float32)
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


def _inv(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _tile_index(a, b, freq):
    """Flat TILE x TILE texel index of surface coordinates a, b (mm) at ``freq`` texels per mm (intp: np.take's own type)."""
    i = np.multiply(a, freq).astype(np.intp)
    i &= TILE - 1
    i <<= 8
    j = np.multiply(b, freq).astype(np.intp)
    j &= TILE - 1
    i |= j
    return i


def shade_rgb(render_out, T_world_cam=None, *, light=None, seed=0, noise_dn=2.0):
    """RGB image (H, W, 3) uint8 of a rendered view under a surgical spot light.

    ``render_out`` is ``render_view``'s dict (depth_mm, normal_cam, material, hit, K,
    T_world_scene; normal_scene is used when present). ``T_world_cam`` (defaults to
    render_out's) places a world-fixed light; ``light`` a SurgicalLight (default: the surgical
    light by the camera); ``seed`` sets the blood pattern, global gain (0.85-1.2), white
    balance (+-6 % per channel) and the sensor noise (``noise_dn`` std in 8-bit levels, plus
    shot noise 0.08 sqrt(level)).
    """
    import cv2

    for k in ("depth_mm", "normal_cam", "material", "hit", "K", "T_world_scene"):
        if k not in render_out:
            raise ShadingError(f"render_out lacks {k!r}: pass the dict returned by render_view")
    light = SurgicalLight() if light is None else light
    if not isinstance(light, SurgicalLight):
        raise ShadingError(f"light must be a SurgicalLight, got {type(light).__name__}")
    T_world_cam = np.asarray(render_out["T_world_cam"] if T_world_cam is None else T_world_cam, np.float64)
    f32 = np.float32
    z_all = render_out["depth_mm"]
    H, W = z_all.shape
    K = np.asarray(render_out["K"], np.float64)
    if K.shape != (3, 3) or render_out["normal_cam"].shape != (H, W, 3) or render_out["material"].shape != (H, W):
        raise ShadingError(f"render_out arrays disagree: depth {z_all.shape}, normal_cam {render_out['normal_cam'].shape}, "
                           f"material {render_out['material'].shape}, K {K.shape}")
    # Per-capture random draws (in a fixed order): blood pattern, gain, white balance, noise offset.
    rng = np.random.default_rng(seed)
    off = rng.uniform(0, 1000, 3).astype(f32)
    thr = f32(rng.uniform(0.58, 0.72))
    gain = rng.uniform(0.85, 1.2)
    wb = 1.0 + rng.uniform(-0.06, 0.06, 3)
    noise_off = int(rng.integers(0, _NOISE_SLACK))
    _, low = _tiles()
    blood_tile = np.clip((low - thr) * f32(12.0), 0.0, 1.0).reshape(-1)
    tex_table, spec_table, lut = _texture_table(), _spec_table(), _gamma_table()
    sigma_lut = (f32(noise_dn) + f32(0.08) * np.sqrt(lut)).astype(np.float32)
    noise = _noise_bank(H * W * 3)[noise_off:noise_off + H * W * 3].reshape(H, W, 3)
    xn_all, yn_all, V_all, bg_all = _view_grid(K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H)
    m_all = render_out["material"].astype(np.intp)
    m_all += 1  # table row; 0 = miss
    # Where blood may be: wound tissue, and bone/cartilage/skin within ~1.2 % of the width of it.
    code = np.take(_BLOOD_CODE, m_all)
    tissue = (code == 1).view(np.uint8)
    rim = max(3, int(round(0.012 * W)))
    near = cv2.dilate(tissue, np.ones((2 * rim + 1, 2 * rim + 1), np.uint8))
    bloody_all = tissue.view(bool) | ((code == 2) & near.view(bool))
    del code, tissue, near
    # Scene-frame position p_s = z * (R d) + t (texture coordinates).
    T_scene_cam = _inv(np.asarray(render_out["T_world_scene"], np.float64)) @ T_world_cam
    R, t = T_scene_cam[:3, :3], T_scene_cam[:3, 3]
    # Light in the camera frame.
    if light.position_world is not None:
        T_cam_world = _inv(T_world_cam)
        Lp = T_cam_world[:3, :3] @ np.asarray(light.position_world, float) + T_cam_world[:3, 3]
        La = T_cam_world[:3, :3] @ np.asarray(light.aim_world if light.aim_world is not None else T_world_cam[:3, 3], float) + T_cam_world[:3, 3]
    else:
        Lp, La = np.asarray(light.position_cam, float), np.asarray(light.aim_cam, float)
    sd = (La - Lp) / np.linalg.norm(La - Lp)
    ci, co = np.cos(np.radians(light.inner_deg)), np.cos(np.radians(light.outer_deg))
    chan_scale = [f32(gain * wb[c] * (_GAMMA_Q - 1)) for c in range(3)]
    has_ns = "normal_scene" in render_out
    tints = [f32(1.0), f32(1.05), f32(1.1)]
    tints_row, scale_row = np.array(tints, np.float32), np.array(chan_scale, np.float32)  # (3,): channels
    out = np.empty((H, W, 3), np.uint8)

    def shade_span(r0, r1, c0, c1):
        """Linear RGB (r1 - r0, c1 - c0, 3) float32, in gamma-table units, of the pixels in rows r0:r1, columns c0:c1."""
        px_ = np.s_[r0:r1, c0:c1]
        z = z_all[px_]
        xn, yn, V = xn_all[:, c0:c1], yn_all[r0:r1], [v[px_] for v in V_all]
        m = m_all[px_]
        N = render_out["normal_cam"][px_]
        Nx, Ny, Nz = N[..., 0], N[..., 1], N[..., 2]

        def scene_coord(i):
            c = np.add(xn * f32(R[i, 0]), yn * f32(R[i, 1]) + f32(R[i, 2]))
            c *= z
            c += f32(t[i])
            return c

        # The plane the normal faces most (scene frame) carries the texture.
        if has_ns:
            Ns = render_out["normal_scene"][px_]
            ax, ay, az = np.abs(Ns[..., 0]), np.abs(Ns[..., 1]), np.abs(Ns[..., 2])
        else:
            ax, ay, az = (np.abs(Nx * f32(R[i, 0]) + Ny * f32(R[i, 1]) + Nz * f32(R[i, 2])) for i in range(3))
        px, py, pz = scene_coord(0), scene_coord(1), scene_coord(2)
        a = np.where(ax >= np.maximum(ay, az), py, px)
        b = np.where(az >= np.maximum(ax, ay), py, pz)

        # Albedo: per-material colour times (1 + amplitude * texture).
        idx = _tile_index(a, b, np.take(_TEX_FREQ, m))
        idx += m << 16
        texmod = np.take(tex_table, idx)
        albedo = [np.take(_ALBEDO[:, c], m) * texmod for c in range(3)]
        # Blood: thresholded low-frequency blobs where blood may be; wetter (ks + 0.6).
        a += off[0]
        b += off[1]
        blood = np.take(blood_tile, _tile_index(a, b, f32(1.0 / 1.6)))
        blood *= bloody_all[px_]
        for c in range(3):
            albedo[c] += blood * (_BLOOD[c] - albedo[c])
        ks = np.take(_KS, m)
        ks += blood * f32(0.6)

        Lx = f32(Lp[0]) - xn * z
        Ly = f32(Lp[1]) - yn * z
        Lz = f32(Lp[2]) - z
        d2 = Lx * Lx
        d2 += Ly * Ly
        d2 += Lz * Lz
        d2 += f32(1e-6)
        inv_d = 1.0 / np.sqrt(d2)
        Lx *= inv_d
        Ly *= inv_d
        Lz *= inv_d
        # Spot: smoothstep of the cosine to the spot axis between the outer and inner cone.
        s = Lx * f32(-sd[0] / (ci - co))
        s += Ly * f32(-sd[1] / (ci - co))
        s += Lz * f32(-sd[2] / (ci - co))
        s -= f32(co / (ci - co))
        np.clip(s, 0.0, 1.0, out=s)
        E = s * s
        s *= f32(-2.0)
        s += f32(3.0)
        E *= s
        # Inverse-square falloff normalised at reference_mm, capped at 4x.
        q = np.divide(f32(light.reference_mm ** 2), d2, out=d2)
        np.minimum(q, f32(4.0), out=q)
        E *= q
        E *= f32(light.intensity)
        ndl = Nx * Lx
        ndl += Ny * Ly
        ndl += Nz * Lz
        np.maximum(ndl, 0.0, out=ndl)
        # Blinn-Phong half vector.
        Lx += V[0]
        Ly += V[1]
        Lz += V[2]
        hn = Lx * Lx
        hn += Ly * Ly
        hn += Lz * Lz
        np.sqrt(hn, out=hn)
        hn += f32(1e-6)
        ndh = Nx * Lx
        ndh += Ny * Ly
        ndh += Nz * Lz
        ndh /= hn
        # (n.h)^shininess from a per-material table (nearest of 8192 bins).
        ndh *= f32(_SPEC_Q - 1)
        ndh += f32(0.5)
        sq = ndh.astype(np.intp)
        np.clip(sq, 0, _SPEC_Q - 1, out=sq)
        sq += m * _SPEC_Q
        spec = np.take(spec_table, sq)
        spec *= ks
        spec *= E
        spec *= ndl > 0
        E *= ndl
        E += f32(light.ambient)  # diffuse + ambient factor

        # Gain and white balance fold into the gamma table's index; then read + shot noise.
        miss = ~render_out["hit"][px_]
        lin = np.empty(z.shape + (3,), np.float32)
        for c in range(3):
            ch = lin[..., c]
            np.multiply(albedo[c], E, out=ch)
            ch += spec
            np.copyto(ch, bg_all[r0:r1] * tints[c], where=miss)  # background: dim theatre, slight vertical gradient
            ch *= chan_scale[c]
        return lin

    def shade_rows(r0, r1):
        # Only the columns between the block's first and last hit are shaded; outside them every
        # pixel is background, one gamma-table entry per row and channel (the same arithmetic as a
        # miss inside the span), plus the sensor noise.
        c0, c1 = hit_column_span(render_out["hit"][r0:r1])
        n = r1 - r0
        noise_b = noise[r0:r1]
        img = np.empty((n, W, 3), np.float32)
        if c1 - c0 < W:
            lin_bg = bg_all[r0:r1, :, None] * tints_row
            lin_bg *= scale_row
            lin_bg += f32(0.5)
            gi = lin_bg.astype(np.intp)
            lut_bg, sig_bg = np.take(lut, gi, mode="clip"), np.take(sigma_lut, gi, mode="clip")
            for cs in (np.s_[:, :c0], np.s_[:, c1:]):
                np.multiply(sig_bg, noise_b[cs], out=img[cs])
                img[cs] += lut_bg
        if c1 > c0:
            lin = shade_span(r0, r1, c0, c1)
            lin += f32(0.5)
            gi = lin.astype(np.intp)
            sig = np.take(sigma_lut, gi, mode="clip")
            sig *= noise_b[:, c0:c1]
            sig += np.take(lut, gi, mode="clip")
            img[:, c0:c1] = sig
        out[r0:r1] = cv2.add(img.reshape(n, W * 3), 0.0, dtype=cv2.CV_8U).reshape(n, W, 3)

    rows = max(8, _CHUNK_PIXELS // max(W, 1))  # row blocks small enough for the temporaries to stay in cache
    for r0 in range(0, H, rows):
        shade_rows(r0, min(H, r0 + rows))
    return out
