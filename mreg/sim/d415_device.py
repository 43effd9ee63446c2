"""A population of D415 units: what differs from one physical camera (and one wound) to the next.

A unit (``D415Unit``, frozen) is drawn per capture session by ``draw_unit`` from its own random
stream ``np.random.default_rng([seed, session, 183])`` (with ``units = N > 0``: that stream picks
one of N units, each drawn from ``default_rng([seed, 183, index, 1])``, so sessions revisit
units). ``d415.capture_depth(..., unit=unit)`` applies it; ``reported_cam`` gives the camera
with the unit's (wrong) depth-to-colour extrinsics that the alignment uses. Effects, in the
depth imager's frame (pixels (u, v), principal point (cx, cy), normalised radius
r = |((u - cx) / fx, (v - cy) / fy)|):

- bias field at the reference depth z_ref = ``bias_ref_depth_mm`` (500 mm):
  B(u, v) = rms * N(sqrt(1 - f) W(u, v) + sqrt(f) Ring(r)), with W the smooth wavy field
  (``camera._unit_field`` of the unit's ``bias_seed``), Ring(r) = cos(2 pi r / lambda + phi) made
  zero-mean and unit-RMS over the image, f the ring share of the variance and N(.) scaling to
  zero mean and unit RMS, so the field's RMS over the image is exactly ``rms``. It is a
  disparity offset, so the depth bias grows as (z / z_ref)^2 (as the single-unit model);
- slow drift: D(t) = drift_rms [(cos(w t + psi) - cos psi) W1 + (sin(w t + psi) - sin psi) W2],
  w = 2 pi / period: zero at t = 0, up to 2 drift_rms RMS at half a period;
- under-surface bias: the surface reads deeper along the ray by scale * s_m on material m
  (light scatters below skin, fat, cartilage, muscle; ~0 on bone and metal);
- coherent holes on wet tissue: invalid where
  wetness * specularity_m * (n.h)^k * exp(sigma g - sigma^2 / 2) > threshold, h the half vector
  from the imagers' midpoint to the projector or the surgical light, k a broad lobe, g a smooth
  N(0, 1) field drawn per frame (the wet film's patches), wetness per session;
- foreground fattening: a pixel within ``edge_fattening_px`` (disk) of a nearer surface that lies
  beyond the depth-edge step (max(edge_jump_mm, edge_jump_rel z)) takes the nearer depth;
- depth-to-colour extrinsic error: the unit reports R_rep = R_err R, t_rep = t + dt
  (|R_err| and |dt| drawn, random directions); depth is measured with the true extrinsics and
  aligned to colour with the reported ones.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from mreg.geometry.se3_np import so3_exp, so3_log
from mreg.sim.d415_noise import CameraError, smooth_unit_field


class DeviceError(CameraError):
    """Bad device-population config or unit."""


DEVICE_STREAM = 183  # the third entry of the unit's random stream key


@dataclasses.dataclass(frozen=True)
class D415Unit:
    """One physical D415 (and the wound's wetness in its session); see the module docstring.

    ``unit_id`` names the unit (equal ids: the same unit); ``bias_rms_mm`` RMS of the bias field at
    ``bias_ref_depth_mm`` (t = 0); ``ring_fraction`` share of its variance in the rings,
    ``ring_wavelength`` / ``ring_phase_rad`` of Ring(r) (r in normalised image units);
    ``drift_*`` the slow drift; ``subsurface_mm`` under-surface bias by material id (order of
    scene_parts.MATERIALS); ``wetness`` in [0, 1] and the ``wet_*`` lobe; ``edge_fattening_px``;
    ``extrinsic_rotvec_err_rad`` / ``extrinsic_trans_err_mm`` the calibration error.
    """

    unit_id: int
    bias_seed: int
    bias_rms_mm: float
    bias_ref_depth_mm: float
    bias_grid: tuple
    ring_fraction: float
    ring_wavelength: float
    ring_phase_rad: float
    drift_rms_mm: float
    drift_period_s: float
    drift_phase_rad: float
    subsurface_mm: tuple
    wetness: float
    wet_shininess: float
    wet_threshold: float
    wet_patch_sigma: float
    wet_patch_grid: tuple
    edge_fattening_px: int
    extrinsic_rotvec_err_rad: tuple
    extrinsic_trans_err_mm: tuple


# --------------------------------------------------------------------------- config


def _range(cfg, key, lo=None, hi=None):
    r = tuple(float(x) for x in cfg[key])
    if len(r) != 2 or r[0] > r[1] or (lo is not None and r[0] < lo) or (hi is not None and r[1] > hi):
        raise DeviceError(f"camera.device.{key} must be a range (low, high) with low <= high within "
                          f"[{lo}, {hi}]; got {cfg[key]!r}")
    return r


def _uniform(rng, r):
    return float(r[0] + (r[1] - r[0]) * rng.random())


def _random_direction(rng):
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def subsurface_table(subsurface_mm, materials):
    """Under-surface bias (mm) per material id, a tuple in the order of ``materials``.

    ``subsurface_mm``: mapping material name -> mm; materials it does not name get 0. A name
    that is not a material raises DeviceError.
    """
    names = dict(subsurface_mm)
    unknown = sorted(set(names) - set(materials))
    if unknown:
        raise DeviceError(f"camera.device.subsurface_mm names unknown materials {unknown}; known: {list(materials)}")
    return tuple(float(names[m]) if m in names else 0.0 for m in materials)


def draw_unit(device_cfg, seed, session, noise_cfg, materials):
    """The D415 unit of capture session ``session`` (``D415Unit``), or None when the population is off.

    ``device_cfg``: ``cfg.camera.device``; ``noise_cfg``: the bench's noise config (its
    ``bias_ref_depth_mm`` and ``bias_grid``); ``materials``: scene_parts.MATERIALS (ids of
    ``subsurface_mm``). Draws only from its own streams (see the module docstring).
    """
    c = device_cfg
    if not bool(c.population):
        return None
    units = int(c.units)
    if units < 0:
        raise DeviceError(f"camera.device.units must be >= 0 (0: a new unit per session); got {units}")
    if float(c.wet_threshold) <= 0 or float(c.wet_shininess) <= 0:
        raise DeviceError("camera.device.wet_threshold and wet_shininess must be > 0")
    rng = np.random.default_rng([int(seed), int(session), DEVICE_STREAM])
    if units:
        index = int(rng.integers(units))
        rng = np.random.default_rng([int(seed), DEVICE_STREAM, index, 1])
    bias_seed = int(rng.integers(2 ** 31 - 3))
    bias = _range(c, "bias_rms_mm", 0.0)
    ring = _range(c, "ring_fraction", 0.0, 1.0)
    lam = _range(c, "ring_wavelength", 1e-3)
    drift = _range(c, "drift_rms_mm", 0.0)
    period = _range(c, "drift_period_s", 1e-3)
    sub = _range(c, "subsurface_scale", 0.0)
    wet = _range(c, "wetness", 0.0, 1.0)
    fat = _range(c, "edge_fattening_px", 0.0)
    rot = _range(c, "extrinsic_rot_err_deg", 0.0)
    trans = _range(c, "extrinsic_trans_err_mm", 0.0)
    unit = dict(bias_rms_mm=_uniform(rng, bias), ring_fraction=_uniform(rng, ring), ring_wavelength=_uniform(rng, lam),
                ring_phase_rad=_uniform(rng, (0.0, 2 * np.pi)), drift_rms_mm=_uniform(rng, drift),
                drift_period_s=_uniform(rng, period), drift_phase_rad=_uniform(rng, (0.0, 2 * np.pi)))
    scale = _uniform(rng, sub)
    table = subsurface_table(c.subsurface_mm, materials)
    wetness = _uniform(rng, wet)
    fattening = int(np.floor(_uniform(rng, (fat[0], fat[1] + 1.0 - 1e-9))))  # integers low..high, equally likely
    rotvec = np.radians(_uniform(rng, rot)) * _random_direction(rng)
    dt = _uniform(rng, trans) * _random_direction(rng)
    if units:  # the wound's wetness belongs to the session, not to the revisited unit
        wetness = _uniform(np.random.default_rng([int(seed), int(session), DEVICE_STREAM, 2]), wet)
    return D415Unit(unit_id=bias_seed, bias_seed=bias_seed, bias_ref_depth_mm=float(noise_cfg.bias_ref_depth_mm),
                    bias_grid=tuple(int(x) for x in noise_cfg.bias_grid), subsurface_mm=tuple(scale * s for s in table),
                    wetness=wetness, wet_shininess=float(c.wet_shininess), wet_threshold=float(c.wet_threshold),
                    wet_patch_sigma=float(c.wet_patch_sigma), wet_patch_grid=tuple(int(x) for x in c.wet_patch_grid),
                    edge_fattening_px=fattening, extrinsic_rotvec_err_rad=tuple(float(x) for x in rotvec),
                    extrinsic_trans_err_mm=tuple(float(x) for x in dt), **unit)


def bias_rms_mm_at(unit, z_mm=500.0):
    """RMS (mm) of the unit's bias field over the image at depth ``z_mm`` (t = 0): grows as z^2."""
    return float(unit.bias_rms_mm * (float(z_mm) / unit.bias_ref_depth_mm) ** 2)


# --------------------------------------------------------------------------- bias field


def ring_pattern(unit, intrinsics, u, v):
    """cos(2 pi r / wavelength + phase) at pixel coordinates (u, v) (broadcast), r the normalised radius."""
    x = (np.asarray(u, np.float64) - intrinsics.cx) / intrinsics.fx
    y = (np.asarray(v, np.float64) - intrinsics.cy) / intrinsics.fy
    return np.cos(2 * np.pi * np.hypot(x, y) / unit.ring_wavelength + unit.ring_phase_rad)


def _normalised(f):
    f = np.asarray(f, np.float64) - np.mean(f)
    rms = np.sqrt(np.mean(f * f))
    return f / rms if rms > 0 else f


@functools.lru_cache(maxsize=16)
def ring_field(unit, intrinsics):
    """The ring component Ring(r), (H, W) float64, zero mean and unit RMS over the image."""
    v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width]
    f = _normalised(ring_pattern(unit, intrinsics, u, v))
    f.setflags(write=False)
    return f


@functools.lru_cache(maxsize=16)
def _static_bias_mm(unit, intrinsics):
    H, W = intrinsics.height, intrinsics.width
    rows, cols = unit.bias_grid
    wavy = smooth_unit_field(H, W, unit.bias_seed, rows, cols).astype(np.float64)
    f = np.sqrt(1.0 - unit.ring_fraction) * wavy + np.sqrt(unit.ring_fraction) * ring_field(unit, intrinsics)
    f = (unit.bias_rms_mm * _normalised(f)).astype(np.float32)
    f.setflags(write=False)
    return f


def bias_field_mm(unit, intrinsics, time_s=0.0):
    """The unit's bias at its reference depth, (H, W) float32 mm, at time ``time_s`` (module docstring).

    ``intrinsics``: the depth mode's ``StreamIntrinsics``. The bias at depth z is
    ``bias_field_mm * (z / unit.bias_ref_depth_mm)**2``.
    """
    f = _static_bias_mm(unit, intrinsics)
    if not unit.drift_rms_mm or not time_s:
        return f.copy()
    H, W = intrinsics.height, intrinsics.width
    rows, cols = unit.bias_grid
    a = 2 * np.pi * float(time_s) / unit.drift_period_s + unit.drift_phase_rad
    p = unit.drift_phase_rad
    w1 = np.float32(unit.drift_rms_mm * (np.cos(a) - np.cos(p)))
    w2 = np.float32(unit.drift_rms_mm * (np.sin(a) - np.sin(p)))
    out = smooth_unit_field(H, W, unit.bias_seed + 1, rows, cols) * w1
    out += smooth_unit_field(H, W, unit.bias_seed + 2, rows, cols) * w2
    out += f
    return out


# --------------------------------------------------------------------------- surface effects


@functools.lru_cache(maxsize=8)
def _ray_cos(intrinsics):
    """(H, W) float32 z / |p| of each depth pixel's ray."""
    v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width]
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    out = (1.0 / np.sqrt(1.0 + x * x + y * y)).astype(np.float32)
    out.setflags(write=False)
    return out


def subsurface_depth(depth_mm, material, unit, intrinsics):
    """Depth (H, W) float32 read below the surface: + s_m along the ray on material m (0 stays 0)."""
    z = np.asarray(depth_mm, np.float32)
    table = np.asarray(unit.subsurface_mm, np.float32)
    if material is None or not table.any():
        return z.copy()
    padded = np.concatenate([[0.0], table, [0.0]]).astype(np.float32)  # id -1 (miss) and ids past the table: 0
    s = np.take(padded, np.asarray(material).astype(np.intp) + 1, mode="clip")
    s *= _ray_cos(intrinsics)
    s[z <= 0] = 0.0
    s += z
    return s


def fatten_edges(depth_mm, radius_px, jump_mm, jump_rel):
    """Foreground fattening of stereo matching: (depth (H, W) float32, spilled (H, W) bool).

    A pixel with depth whose nearest depth within ``radius_px`` (a disk) is nearer by more than
    max(jump_mm, jump_rel z) takes that nearer depth (the nearer surface spills over it).
    """
    z = np.asarray(depth_mm, np.float32)
    r = int(radius_px)
    if r <= 0:
        return z.copy(), np.zeros(z.shape, bool)
    has = z > 0
    zi = np.where(has, z, np.float32(np.inf))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    near = cv2.erode(zi, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    thr = np.maximum(z * np.float32(jump_rel), np.float32(jump_mm))
    spill = has & (z - near > thr)
    return np.where(spill, near, z).astype(np.float32), spill


def wet_holes(depth_mm, normals_cam, specularity, unit, cam, rng, light_pos_cam=None):
    """(H, W) bool: coherent invalid blobs where the projector or the light mirrors off wet tissue.

    See the module docstring; ``specularity`` (H, W) per pixel (camera.material_specularity),
    the projector midway between the imagers, ``rng`` draws the frame's patch field.
    """
    f32 = np.float32
    z = np.asarray(depth_mm, np.float32)
    H, W = z.shape
    rows, cols = unit.wet_patch_grid
    g = rng.standard_normal((rows + 2, cols + 2)).astype(np.float32)
    out = np.zeros(z.shape, bool)
    spec = np.asarray(specularity, np.float32)
    if unit.wetness <= 0:
        return out
    cand = np.flatnonzero((z > 0) & (spec * f32(unit.wetness) * f32(np.exp(unit.wet_patch_sigma * np.abs(g).max()))
                                     > f32(unit.wet_threshold)))
    if cand.size == 0:
        return out
    patch = cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC).ravel()[cand]
    sig = f32(unit.wet_patch_sigma)
    gain = spec.ravel()[cand] * f32(unit.wetness) * np.exp(sig * patch - sig * sig / 2)
    keep = gain > f32(unit.wet_threshold)  # the lobe is <= 1
    cand, gain = cand[keep], gain[keep]
    if cand.size == 0:
        return out
    vs, us = np.divmod(cand, W)
    K = cam.K_depth
    zz = z.ravel()[cand]
    px = ((us - K[0, 2]) / K[0, 0]).astype(f32) * zz
    py = ((vs - K[1, 2]) / K[1, 1]).astype(f32) * zz
    n = np.asarray(normals_cam, np.float32).reshape(-1, 3)[cand]
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    nn = f32(1.0) / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), f32(1e-12))
    ex = f32(cam.baseline_mm / 2)  # the projector, between the imagers; also where the view is taken from
    vx, vy, vz = ex - px, -py, -zz
    vn = f32(1.0) / np.sqrt(vx * vx + vy * vy + vz * vz)
    vx, vy, vz = vx * vn, vy * vn, vz * vn
    best = np.zeros(cand.size, np.float32)
    sources = [(ex, 0.0, 0.0)] + ([tuple(np.asarray(light_pos_cam, np.float64))] if light_pos_cam is not None else [])
    for sx, sy, sz in sources:
        lx, ly, lz = f32(sx) - px, f32(sy) - py, f32(sz) - zz
        ln = f32(1.0) / np.maximum(np.sqrt(lx * lx + ly * ly + lz * lz), f32(1e-12))
        hx, hy, hz = lx * ln + vx, ly * ln + vy, lz * ln + vz
        hn = f32(1.0) / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), f32(1e-12))
        np.maximum(best, np.abs(nx * hx + ny * hy + nz * hz) * hn, out=best)
    best *= nn
    out.ravel()[cand] = gain * best ** f32(unit.wet_shininess) > f32(unit.wet_threshold)
    return out


# --------------------------------------------------------------------------- extrinsics


def reported_cam(cam, unit):
    """The D415 ``cam`` with the unit's reported depth-to-colour extrinsics (R_err R, t + dt)."""
    R = so3_exp(unit.extrinsic_rotvec_err_rad) @ cam.T_colour_depth[:3, :3]
    rotvec = so3_log(R)
    t = np.asarray(cam.colour_translation_mm, np.float64) + np.asarray(unit.extrinsic_trans_err_mm)
    return dataclasses.replace(cam, colour_translation_mm=tuple(float(x) for x in t),
                               colour_rotvec_rad=tuple(float(x) for x in rotvec.ravel()))


def moved_view(view, K, T_view_moved, iterations=2, edge_tol_mm=2.0):
    """(depth_mm, hit) of a camera moved slightly from ``view``'s (same K), from the view's own depth.

    ``view``: a render_view dict (``depth_mm``, ``hit``) of a pinhole camera with intrinsics K;
    ``T_view_moved`` (4, 4) maps the moved camera's coordinates into the view's (a fraction of a
    degree and a few mm). Each moved pixel's ray X = s R r + t meets the surface where its z in
    the view equals the view's depth at X's projection: s is found by fixed-point iteration from
    the pixel's own depth (parallax of a few mm moves the projection by ~1e-3 px per mm of s, so
    it converges in one or two steps; it starts from the nearest depth around the pixel, so it
    finds the nearer of two surfaces on one ray), reading the depth bilinearly where that agrees with the
    nearest pixel to ``edge_tol_mm`` and the nearest pixel across depth edges. Returns a dict
    with depth_mm (H, W) float32 (0 where nothing is hit) and hit (H, W) bool.
    """
    f32 = np.float32
    z = np.asarray(view["depth_mm"], np.float32)
    hit = np.asarray(view["hit"], bool)
    H, W = z.shape
    K = np.asarray(K, np.float64)
    T = np.asarray(T_view_moved, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    a = [f32(R[i, 0]) * xn + f32(R[i, 1]) * yn + f32(R[i, 2]) for i in range(3)]
    fx, fy, cx, cy = (f32(K[0, 0]), f32(K[1, 1]), f32(K[0, 2]), f32(K[1, 2]))
    if not hit.any():
        return dict(depth_mm=np.zeros_like(z), hit=np.zeros_like(hit))
    # start from the nearest depth within the largest pixel shift, so that where the ray meets two
    # surfaces the iteration finds the nearer one (the one the moved camera sees)
    angle = np.linalg.norm(so3_log(R))
    shift_px = max(K[0, 0], K[1, 1]) * (angle + np.linalg.norm(t) / max(float(z[hit].min()), 1.0))
    r = int(np.ceil(shift_px)) + 1
    near = cv2.erode(np.where(hit, z, f32(np.inf)), np.ones((2 * r + 1, 2 * r + 1), np.uint8),
                     borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    s = np.where(np.isfinite(near), near, f32(z[hit].max())).astype(np.float32)
    for _ in range(int(iterations)):
        X = s * a[0] + f32(t[0])
        Y = s * a[1] + f32(t[1])
        Z = s * a[2] + f32(t[2])
        Z = np.where(Z > 1e-6, Z, f32(1e-6))
        mx = X / Z * fx + cx
        my = Y / Z * fy + cy
        z_lin = cv2.remap(z, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        z_near = cv2.remap(z, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        z_t = np.where(np.abs(z_lin - z_near) < f32(edge_tol_mm), z_lin, z_near)
        s = np.where(z_t > 0, (z_t - f32(t[2])) / a[2], s)
    moved_hit = (z_near > 0) & (z_t > 0) & (s > 0)  # the view's depth is 0 exactly where it hits nothing
    return dict(depth_mm=np.where(moved_hit, s, f32(0.0)).astype(np.float32), hit=moved_hit)


def has_extrinsic_error(unit):
    return unit is not None and (any(unit.extrinsic_rotvec_err_rad) or any(unit.extrinsic_trans_err_mm))


def edge_offset_px(cam, unit, z_mm=500.0):
    """Median colour-pixel shift (px) between the true and the reported extrinsics of points at depth ``z_mm``.

    Points of the depth image's pixel grid (every 8th) at z-depth ``z_mm`` projected into the
    colour image with ``cam.T_colour_depth`` and with the reported one.
    """
    rep = reported_cam(cam, unit)
    v, u = np.mgrid[0:cam.depth.height:8, 0:cam.depth.width:8]
    z = np.full(u.shape, float(z_mm))
    p = np.stack([(u - cam.depth.cx) / cam.depth.fx * z, (v - cam.depth.cy) / cam.depth.fy * z, z], -1).reshape(-1, 3)

    def project(T):
        q = p @ T[:3, :3].T + T[:3, 3]
        return (q[:, :2] / q[:, 2:]) * [cam.colour.fx, cam.colour.fy]

    return float(np.median(np.linalg.norm(project(rep.T_colour_depth) - project(cam.T_colour_depth), axis=1)))
