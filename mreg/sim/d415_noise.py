"""The D415's depth noise: the config of the whole D415 model, Intel's RMS formula, the per-device
bias field, spatially correlated disparity noise, quantisation to the z16 unit.

Pure NumPy/OpenCV functions, seeded with ``np.random.Generator``. Every parameter, its default,
formula and source is listed in ``data_specs/d415.md``. Noise is applied in the disparity domain
of the depth imager: the smooth per-device bias field plus spatially correlated per-pixel
disparity noise, then quantisation.
"""

from __future__ import annotations

import functools

import cv2
import ml_collections
import numpy as np


class CameraError(ValueError):
    """Bad input to the D415 model (shape, mode, parameter)."""


# --------------------------------------------------------------------------- config

# Specularity of the scene's materials (modelling choice, not a measurement): wet cartilage and
# metal retractors give the highlights that saturate the imagers; with the default threshold 0.5
# a specularity <= 0.5 never does. Keys in the order of mreg.sim.scene_parts.MATERIALS (material ids).
SPECULARITY_BY_MATERIAL = {"bone": 0.7, "cartilage": 0.9, "skin": 0.3, "fat": 0.6, "muscle": 0.6,
                           "remnant": 0.6, "metal": 1.0, "drape": 0.0, "table": 0.8, "rig": 0.5,
                           "glove": 0.4, "gauze": 0.0, "gauze_bloody": 0.6, "plastic": 0.7, "marker": 1.0,
                           "drape_blue": 0.0, "drape_green": 0.0, "floor": 0.6, "wall": 0.0, "equipment": 0.6}


def default_noise_config():
    """Every parameter of the noise / invalid-pixel model with its default (d415.md)."""
    c = ml_collections.ConfigDict()
    c.enabled = True  # False: exact depth, only geometric invalidity (range, bands, occlusion, >grazing_full)
    # (b) per-pixel random disparity noise: RMS_z = z^2 * subpixel / (fx * B)
    c.subpixel_rms_px = 0.08
    c.noise_corr_sigma_px = 1.0  # Gaussian correlation of the disparity noise (matching window)
    # (a) smooth per-device bias (distortion) field: RMS at bias_ref_depth_mm, grows as z^2
    c.bias_rms_mm = 0.5
    c.bias_ref_depth_mm = 500.0
    c.bias_grid = (5, 8)  # (rows, cols) of the coarse random grid, cubic-upsampled to the image
    c.device_seed = 415  # fixes the bias field of the simulated unit
    c.bias_drift_rms_mm = 0.0  # optional slow drift of the field (RMS at the reference depth)
    c.bias_drift_period_s = 120.0
    # (c) quantisation to the camera's depth unit (D415.depth_unit_mm)
    c.quantise = True
    # invalid pixels
    c.max_range_mm = 4000.0
    c.grazing_start_deg = 70.0  # angle(normal, ray) where dropout starts
    c.grazing_full_deg = 85.0  # ... and where every pixel is invalid (linear in between)
    c.specular_threshold = 0.5  # invalid where specularity * (n.h)^shininess > threshold
    c.specular_shininess = 200.0
    # specularity in [0, 1] indexed by material id (ids outside the table, e.g. -1 = miss: 0);
    # the default follows the order of mreg.sim.scene_parts.MATERIALS (see SPECULARITY_BY_MATERIAL)
    c.material_specularity = tuple(SPECULARITY_BY_MATERIAL.values())
    c.edge_jump_mm = 10.0  # depth step that makes a depth edge: > max(edge_jump_mm, edge_jump_rel * z)
    c.edge_jump_rel = 0.02
    c.edge_flying_prob = 0.5  # edge pixel gets a depth interpolated between the two surfaces
    c.edge_invalid_prob = 0.3  # edge pixel is dropped (the rest keep their own depth)
    c.dropout_rate = 0.002  # random isolated invalid pixels
    return c


def resolve_noise_config(cfg=None):
    """Defaults updated by ``cfg`` (dict or ConfigDict); unknown keys raise CameraError."""
    out = default_noise_config()
    if cfg is None:
        return out
    items = cfg.items() if hasattr(cfg, "items") else dict(cfg).items()
    for k, v in items:
        if k not in out:
            raise CameraError(f"unknown noise config key {k!r}; known: {sorted(out.keys())}")
        old = out[k]
        if isinstance(old, float) and isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            v = float(v)
        if isinstance(old, tuple) and isinstance(v, list):
            v = tuple(v)
        out[k] = v
    if out.grazing_full_deg <= out.grazing_start_deg:
        raise CameraError("grazing_full_deg must exceed grazing_start_deg")
    if not 0 <= out.edge_flying_prob + out.edge_invalid_prob <= 1:
        raise CameraError("edge_flying_prob + edge_invalid_prob must lie in [0, 1]")
    return out


# --------------------------------------------------------------------------- checks


def check_depth(depth_mm, cam=None):
    d = np.asarray(depth_mm)
    if d.ndim != 2:
        raise CameraError(f"depth must be (H, W); got shape {d.shape}")
    if cam is not None and d.shape != (cam.depth.height, cam.depth.width):
        raise CameraError(f"depth shape {d.shape} does not match the depth mode "
                          f"{cam.depth.width}x{cam.depth.height} (expected ({cam.depth.height}, {cam.depth.width}))")
    return d.astype(np.float32, copy=False)


def check_image(a, shape, name):
    """A float32 copy of ``a``, which must have shape ``shape``."""
    a = np.asarray(a, np.float32)
    if a.shape != tuple(shape):
        raise CameraError(f"{name} must have shape {tuple(shape)}; got {a.shape}")
    return a.copy()


def check_image3(a, shape, name):
    a = np.asarray(a)
    if a.shape != tuple(shape) + (3,):
        raise CameraError(f"{name} must have shape {tuple(shape) + (3,)}; got {a.shape}")
    return a


# --------------------------------------------------------------------------- noise


def axial_rms_mm(z_mm, fx_px, baseline_mm=55.0, subpixel=0.08):
    """Intel's depth RMS error: z^2 * subpixel / (fx * baseline), mm (broadcasts)."""
    z = np.asarray(z_mm, np.float64)
    return z * z * subpixel / (fx_px * baseline_mm)


@functools.lru_cache(maxsize=32)
def smooth_unit_field(height, width, seed, rows, cols):
    """Smooth zero-mean unit-RMS field (H, W) float32: a (rows x cols) N(0,1) grid, cubic-upsampled."""
    g = np.random.default_rng(seed).standard_normal((rows + 2, cols + 2)).astype(np.float32)
    # one cell of margin on each side so the image edges are not the grid's clamped border
    big = cv2.resize(g, (width * (cols + 2) // cols + 2, height * (rows + 2) // rows + 2), interpolation=cv2.INTER_CUBIC)
    oy = (big.shape[0] - height) // 2
    ox = (big.shape[1] - width) // 2
    f = big[oy:oy + height, ox:ox + width].astype(np.float64)
    f -= f.mean()
    f /= np.sqrt(np.mean(f * f))
    f = f.astype(np.float32)
    f.setflags(write=False)
    return f


def bias_field_mm(height, width, cfg=None, time_s=0.0):
    """Bias at the reference depth, (H, W) float32 mm: fixed per device_seed (+ slow drift).

    The bias at depth z is ``bias_field_mm * (z / bias_ref_depth_mm)**2``.
    """
    c = resolve_noise_config(cfg)
    rows, cols = (int(x) for x in c.bias_grid)
    seed = int(c.device_seed)
    f = c.bias_rms_mm * smooth_unit_field(height, width, seed, rows, cols)
    if c.bias_drift_rms_mm:
        w = 2 * np.pi * time_s / c.bias_drift_period_s
        f = f + c.bias_drift_rms_mm * (np.cos(w) * smooth_unit_field(height, width, seed + 1, rows, cols)
                                       + np.sin(w) * smooth_unit_field(height, width, seed + 2, rows, cols))
    return f.astype(np.float32)


def standard_normal_f32(rng, shape):
    """Independent N(0, 1) samples, float32 array of ``shape``, by the Box-Muller transform.

    Two uniforms per pair (``rng.random`` float32): r = sqrt(-2 ln(1 - u1)), n = r cos(2 pi u2)
    for the first half of the samples and r sin(2 pi u2) for the second. Exactly normal up to
    float32 resolution (|n| <= 5.8, i.e. a tail beyond it of probability 1e-8 is cut), and about
    twice as fast as ``rng.standard_normal(dtype=np.float32)``.
    """
    n = int(np.prod(shape))
    h = (n + 1) // 2
    u = rng.random(2 * h, dtype=np.float32)
    r, a = u[:h], u[h:]
    np.subtract(np.float32(1.0), r, out=r)  # (0, 1]
    np.log(r, out=r)
    r *= np.float32(-2.0)
    np.sqrt(r, out=r)
    a *= np.float32(2 * np.pi)
    out = np.empty(2 * h, np.float32)
    np.cos(a, out=out[:h])
    np.sin(a, out=out[h:])
    out[:h] *= r
    out[h:] *= r
    return out[:n].reshape(shape)


def correlated_normal(rng, shape, sigma_px):
    """N(0, 1) per pixel, (H, W) float32, Gaussian-correlated with ``sigma_px`` (0: white)."""
    n = standard_normal_f32(rng, shape)
    if sigma_px <= 0:
        return n
    k = cv2.getGaussianKernel(2 * int(np.ceil(3 * sigma_px)) + 1, sigma_px).astype(np.float64)
    n = cv2.sepFilter2D(n, -1, k, k, borderType=cv2.BORDER_REFLECT_101)
    # a separable kernel k (x) k scales the variance by (sum k^2)^2
    return n * np.float32(1.0 / np.sum(k * k))


def apply_depth_noise(depth_mm, cam, rng, cfg=None, time_s=0.0, bias_mm=None):
    """Noisy depth (H, W) float32 mm from exact depth; 0 (no depth) stays 0.

    In the disparity domain of the depth imager, d = fx*B/z:
    d' = d + d_bias + subpixel_rms_px * n, with n unit-variance Gaussian-correlated noise and
    d_bias the per-device bias field (bias_rms_mm at bias_ref_depth_mm, hence ~z^2 in depth);
    z' = fx*B/d', then quantised to ``cam.depth_unit_mm`` (if ``quantise``).
    ``bias_mm`` (H, W): the bias field at bias_ref_depth_mm to use instead of ``bias_field_mm``
    (a drawn unit's, d415_device.bias_field_mm). ``enabled=False`` returns the depth unchanged.
    """
    c = resolve_noise_config(cfg)
    z = check_depth(depth_mm, cam)
    if not c.enabled:
        return z.copy()
    if c.subpixel_rms_px and not isinstance(rng, np.random.Generator):
        raise CameraError(f"apply_depth_noise needs an np.random.Generator (got {type(rng).__name__})")
    fb = np.float32(cam.focal_baseline)
    has = z > 0
    d = np.divide(fb, z, out=np.zeros_like(z), where=has)
    H, W = z.shape
    zr = np.float32(c.bias_ref_depth_mm)
    if bias_mm is not None or c.bias_rms_mm or c.bias_drift_rms_mm:
        # dz = -z^2/(fB) dd: a disparity offset fB*b/zr^2 gives a depth bias b*(z/zr)^2
        bias_d = bias_field_mm(H, W, c, time_s) if bias_mm is None else check_image(bias_mm, z.shape, "bias_mm")
        bias_d *= fb / (zr * zr)
        d -= bias_d
    if c.subpixel_rms_px:
        n = correlated_normal(rng, (H, W), c.noise_corr_sigma_px)
        n *= np.float32(c.subpixel_rms_px)
        d += n
    ok = np.greater(d, 0, out=has, where=has)
    out = np.divide(fb, d, out=np.zeros_like(d), where=ok)
    if c.quantise:
        out = quantise_depth(out, cam.depth_unit_mm)
    return out


def quantise_depth(depth_mm, unit_mm):
    """Round to multiples of the z16 depth unit (values above 65535 units become 0)."""
    z = np.asarray(depth_mm)
    if unit_mm == 1.0 and z.dtype == np.float32:  # the default unit: float32 rounding is exact
        q = np.rint(z)
        q[q > 65535] = 0
        return q
    q = np.rint(np.asarray(depth_mm, np.float64) / unit_mm)
    q[q > 65535] = 0
    return (q * unit_mm).astype(np.float32)
