"""The Intel RealSense D415 as the simulator sees it: modes, noise, invalid pixels, alignment.

Pure NumPy/OpenCV functions, seeded with ``np.random.Generator``. Every parameter,
its default, formula and source is listed in ``data_specs/d415.md``.

Frames (mm): ``depth`` is the depth stream's frame = the left imager (librealsense:
x right, y down, z forward). The right imager sits at ``(+baseline_mm, 0, 0)`` in it
(librealsense reports depth -> infrared 2 extrinsics with translation ``-baseline`` along
x). The colour camera sits about 15 mm on the other side (colour origin at x ~ -15 mm in
the depth frame; librealsense depth -> colour translation ~ +15 mm). ``T_colour_depth``
maps depth-frame points into the colour frame, as librealsense's depth -> colour
``rs2_extrinsics`` (p_colour = R p_depth + t).

Pipeline of ``capture_depth`` (the order of the physical process):
1. geometric invalidity from the true surface: disparity search range (MinZ), maximum
   range, the invalid band at the left image edge (not seen by the right imager), the
   stereo occlusion band (not seen from the right imager, via ``visible_fn``);
2. photometric / matching failures (random): grazing angles, specular spots, edge pixels
   (flying pixels: interpolated between the two surfaces, or dropped), random dropout;
3. depth noise in the disparity domain of the depth imager: the smooth per-device bias
   field plus spatially correlated per-pixel disparity noise (Intel's RMS formula);
4. quantisation to the z16 depth unit.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import ml_collections
import numpy as np

from mreg.geometry.camera import deproject_depth, intrinsics_matrix
from mreg.geometry.se3_np import so3_exp
from mreg.sim.blocks import block_rows, hit_column_span


class CameraError(ValueError):
    """Bad input to the D415 model (shape, mode, parameter)."""


class UnsupportedModeError(CameraError):
    """A stream resolution the D415 does not offer."""


# D415 stream modes (width, height), from the D400 datasheet's supported-format tables.
DEPTH_MODES = ((1280, 720), (848, 480), (640, 480), (640, 360), (480, 270), (424, 240))
COLOUR_MODES = ((1920, 1080), (1280, 720), (960, 540), (848, 480), (640, 480), (640, 360),
                (424, 240), (320, 240), (320, 180))

# Native-mode intrinsics of the model unit (see d415.md for the choice).
DEPTH_NATIVE = dict(width=1280, height=720, fx=940.0, fy=940.0, dcx=1.7, dcy=-2.1)
COLOUR_NATIVE = dict(width=1920, height=1080, fx=1390.0, fy=1390.0, dcx=-3.2, dcy=2.4)


@dataclasses.dataclass(frozen=True)
class StreamIntrinsics:
    """Pinhole intrinsics of one stream mode (pixel centres at integer coordinates)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self):
        """3x3 float64 intrinsics matrix."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

    @property
    def fov_deg(self):
        """(horizontal, vertical) field of view in degrees."""
        h = np.degrees(np.arctan((self.cx + 0.5) / self.fx) + np.arctan((self.width - 0.5 - self.cx) / self.fx))
        v = np.degrees(np.arctan((self.cy + 0.5) / self.fy) + np.arctan((self.height - 0.5 - self.cy) / self.fy))
        return float(h), float(v)


def mode_intrinsics(width, height, native):
    """Intrinsics of mode (width, height) scaled from a native mode.

    The D4xx modes are the native sensor region scaled by height/native_height and
    cropped symmetrically in width (4:3 modes are horizontal crops: D415 depth VGA has a
    ~50 deg HFOV against 65 deg at HD, datasheet). The principal-point offset from the
    image centre scales with the same factor.
    """
    s = height / native["height"]
    return StreamIntrinsics(int(width), int(height), native["fx"] * s, native["fy"] * s,
                            (width - 1) / 2.0 + native["dcx"] * s, (height - 1) / 2.0 + native["dcy"] * s)


def _check_mode(width, height, modes, stream):
    if (int(width), int(height)) not in modes:
        listed = ", ".join(f"{w}x{h}" for w, h in modes)
        raise UnsupportedModeError(f"the D415 has no {stream} mode {width}x{height}; supported: {listed}")


@dataclasses.dataclass(frozen=True)
class D415:
    """The D415 geometry of one configured pair of streams.

    ``depth`` / ``colour``: intrinsics of the selected modes. ``baseline_mm``: left to
    right imager distance, the right imager at +x of the depth frame.
    ``colour_translation_mm`` / ``colour_rotvec_rad``: depth -> colour extrinsics
    (p_colour = R p_depth + t). ``depth_unit_mm``: z16 unit. ``disparity_search_px`` and
    ``disparity_shift_px``: the stereo ASIC's disparity search window [shift, shift+search].
    """

    depth: StreamIntrinsics
    colour: StreamIntrinsics
    baseline_mm: float = 55.0
    colour_translation_mm: tuple = (15.1, -0.1, -0.3)
    colour_rotvec_rad: tuple = (-0.0016, 0.0082, 0.0033)
    depth_unit_mm: float = 1.0
    disparity_search_px: int = 126
    disparity_shift_px: int = 0

    @property
    def K_depth(self):
        return self.depth.K

    @property
    def K_colour(self):
        return self.colour.K

    @property
    def T_colour_depth(self):
        """4x4 float64: depth-frame points -> colour-frame points."""
        T = np.eye(4)
        T[:3, :3] = so3_exp(self.colour_rotvec_rad)
        T[:3, 3] = self.colour_translation_mm
        return T

    @property
    def T_depth_colour(self):
        """4x4 float64: colour-frame points -> depth-frame points."""
        return np.linalg.inv(self.T_colour_depth)

    @property
    def right_imager_origin_mm(self):
        """(3,) centre of projection of the right imager in the depth frame."""
        return np.array([self.baseline_mm, 0.0, 0.0])

    @property
    def focal_baseline(self):
        """fx * baseline (px mm): disparity d = fx*B / z."""
        return self.depth.fx * self.baseline_mm

    @property
    def min_z_mm(self):
        """MinZ = fx*B / (disparity_shift + disparity_search) (Intel tuning guide)."""
        return self.focal_baseline / (self.disparity_shift_px + self.disparity_search_px)

    @property
    def max_z_disparity_mm(self):
        """Largest depth the disparity window allows: fx*B / disparity_shift (inf at shift 0)."""
        return np.inf if self.disparity_shift_px <= 0 else self.focal_baseline / self.disparity_shift_px


def d415(width=640, height=360, colour_width=None, colour_height=None, **overrides):
    """The D415 in depth mode ``width x height`` (default 640x360, the pipeline's mode).

    The colour mode defaults to the same resolution (640x360 where the depth mode has no
    colour twin, i.e. 480x270). ``overrides`` replace any D415 field (e.g.
    ``depth_unit_mm=0.1``, ``baseline_mm=...``, ``depth=StreamIntrinsics(...)``).
    Raises UnsupportedModeError for a mode the D415 does not stream.
    """
    _check_mode(width, height, DEPTH_MODES, "depth")
    if colour_width is None and colour_height is None:
        colour_width, colour_height = (width, height) if (width, height) in COLOUR_MODES else (640, 360)
    _check_mode(colour_width, colour_height, COLOUR_MODES, "colour")
    fields = {f.name for f in dataclasses.fields(D415)}
    unknown = set(overrides) - fields
    if unknown:
        raise CameraError(f"unknown D415 field(s) {sorted(unknown)}; known: {sorted(fields)}")
    cam = D415(depth=mode_intrinsics(width, height, DEPTH_NATIVE),
               colour=mode_intrinsics(colour_width, colour_height, COLOUR_NATIVE))
    cam = dataclasses.replace(cam, **overrides)
    if cam.depth_unit_mm <= 0 or cam.baseline_mm <= 0:
        raise CameraError(f"depth_unit_mm and baseline_mm must be > 0 (got {cam.depth_unit_mm}, {cam.baseline_mm})")
    return cam


# --------------------------------------------------------------------------- config

# Specularity of the scene's materials (modelling choice, not a measurement): wet cartilage and
# metal retractors give the highlights that saturate the imagers; with the default threshold 0.5
# a specularity <= 0.5 never does. Keys in the order of mreg.sim.scene.MATERIALS (material ids).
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
    # the default follows the order of mreg.sim.scene.MATERIALS (see SPECULARITY_BY_MATERIAL)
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


def _depth_array(depth_mm, cam=None):
    d = np.asarray(depth_mm)
    if d.ndim != 2:
        raise CameraError(f"depth must be (H, W); got shape {d.shape}")
    if cam is not None and d.shape != (cam.depth.height, cam.depth.width):
        raise CameraError(f"depth shape {d.shape} does not match the depth mode "
                          f"{cam.depth.width}x{cam.depth.height} (expected ({cam.depth.height}, {cam.depth.width}))")
    return d.astype(np.float32, copy=False)


def _image_like(a, shape, name):
    """A float32 copy of ``a``, which must have shape ``shape``."""
    a = np.asarray(a, np.float32)
    if a.shape != tuple(shape):
        raise CameraError(f"{name} must have shape {tuple(shape)}; got {a.shape}")
    return a.copy()


def _image3(a, shape, name):
    a = np.asarray(a)
    if a.shape != tuple(shape) + (3,):
        raise CameraError(f"{name} must have shape {tuple(shape) + (3,)}; got {a.shape}")
    return a


# --------------------------------------------------------------------------- noise


def axial_rms_mm(z_mm, fx_px, baseline_mm=55.0, subpixel=0.08):
    """Intel's depth RMS error: z^2 * subpixel / (fx * baseline), mm (broadcasts)."""
    z = np.asarray(z_mm, np.float64)
    return z * z * subpixel / (fx_px * baseline_mm)


def expected_depth_noise_mm(z_mm, cam=None, noise_cfg=None):
    """RMS depth error (mm, broadcasts over z_mm) expected of the D415 at depth z_mm.

    The per-pixel disparity noise (``axial_rms_mm`` with the depth mode's fx, the baseline and
    ``subpixel_rms_px``) and the depth unit's quantisation (unit / sqrt(12), when on) in
    quadrature. The smooth bias field is left out: a registration takes most of it up as a
    pose offset, so it hardly shows in the residuals. cam: a D415 (default ``d415()``);
    noise_cfg: a noise config (default ``default_noise_config()``).
    """
    cam = d415() if cam is None else cam
    c = resolve_noise_config(noise_cfg)
    if not c.enabled:
        return np.zeros_like(np.asarray(z_mm, np.float64))
    rms = axial_rms_mm(z_mm, cam.depth.fx, cam.baseline_mm, c.subpixel_rms_px)
    q = cam.depth_unit_mm / np.sqrt(12.0) if c.quantise else 0.0
    return np.sqrt(rms * rms + q * q)


@functools.lru_cache(maxsize=32)
def _unit_field(height, width, seed, rows, cols):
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
    f = c.bias_rms_mm * _unit_field(height, width, seed, rows, cols)
    if c.bias_drift_rms_mm:
        w = 2 * np.pi * time_s / c.bias_drift_period_s
        f = f + c.bias_drift_rms_mm * (np.cos(w) * _unit_field(height, width, seed + 1, rows, cols)
                                       + np.sin(w) * _unit_field(height, width, seed + 2, rows, cols))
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
    z = _depth_array(depth_mm, cam)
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
        bias_d = bias_field_mm(H, W, c, time_s) if bias_mm is None else _image_like(bias_mm, z.shape, "bias_mm")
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


# --------------------------------------------------------------------------- invalid pixels


def range_invalid(depth_mm, cam, cfg=None):
    """(H, W) bool: outside the disparity window [MinZ, MaxZ(shift)] or beyond max_range_mm."""
    c = resolve_noise_config(cfg)
    z = _depth_array(depth_mm, cam)
    has = z > 0
    return has & ((z < cam.min_z_mm) | (z > min(c.max_range_mm, cam.max_z_disparity_mm)))


def right_fov_invalid(depth_mm, cam):
    """(H, W) bool: points the right imager cannot see because they fall left of its image.

    The D4xx 'invalid depth band' at the left edge: u_right = u - fx*B/z < -0.5.
    """
    z = _depth_array(depth_mm, cam)
    has = z > 0
    u = np.arange(z.shape[1], dtype=np.float32)[None, :]
    disp = np.where(has, np.float32(cam.focal_baseline) / np.where(has, z, 1.0), 0.0)
    return has & (u - disp < -0.5)


def occlusion_invalid(depth_mm, cam, visible_fn):
    """(H, W) bool: surface points not visible from the right imager (stereo occlusion band).

    ``visible_fn(origin_cam (3,), points_cam (N, 3)) -> bool (N,)``: True where the segment
    from the origin to the point is unobstructed (depth frame, mm).
    """
    z = _depth_array(depth_mm, cam)
    has = z > 0
    if visible_fn is None or not has.any():
        return np.zeros(z.shape, bool)
    pts = deproject_depth(z, cam.K_depth)[has]
    vis = np.asarray(visible_fn(cam.right_imager_origin_mm, pts.astype(np.float64)), bool).reshape(-1)
    if vis.shape[0] != pts.shape[0]:
        raise CameraError(f"visible_fn returned {vis.shape[0]} flags for {pts.shape[0]} points")
    out = np.zeros(z.shape, bool)
    out[has] = ~vis
    return out


def incidence_cos(depth_mm, normals_cam, cam):
    """(H, W) float32 |cos| of the angle between the surface normal and the viewing ray (1 where no depth)."""
    z = _depth_array(depth_mm, cam)
    n = _image3(normals_cam, z.shape, "normals_cam")
    K = cam.K_depth
    u = ((np.arange(z.shape[1]) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    v = ((np.arange(z.shape[0]) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    out = np.ones(z.shape, np.float32)
    has = z > 0
    rows = block_rows(z.shape[1])
    for r0 in range(0, z.shape[0], rows):  # row blocks (columns between the first and last depth)
        r1 = min(z.shape[0], r0 + rows)
        c0, c1 = hit_column_span(has[r0:r1])
        nx, ny, nz = (n[r0:r1, c0:c1, i].astype(np.float32) for i in range(3))
        ub, vb = u[:, c0:c1], v[r0:r1]
        dot = np.abs(nx * ub + ny * vb + nz)
        norm2 = (ub * ub + vb * vb + np.float32(1.0)) * np.maximum(nx * nx + ny * ny + nz * nz, np.float32(1e-24))
        dot /= np.sqrt(norm2)
        np.minimum(dot, np.float32(1.0), out=dot)
        out[r0:r1, c0:c1] = dot
    out[~has] = 1.0
    return out


def incidence_angle(depth_mm, normals_cam, cam):
    """(H, W) float32 angle (rad) between the surface normal and the viewing ray (0 where no depth)."""
    return np.arccos(incidence_cos(depth_mm, normals_cam, cam))


def grazing_probability(angle_rad, cfg=None):
    """Dropout probability at incidence angle: 0 below grazing_start_deg, linear to 1 at grazing_full_deg."""
    c = resolve_noise_config(cfg)
    a0, a1 = np.radians(c.grazing_start_deg), np.radians(c.grazing_full_deg)
    return np.clip((np.asarray(angle_rad) - a0) / (a1 - a0), 0.0, 1.0)


def grazing_invalid(depth_mm, normals_cam, cam, rng, cfg=None):
    """(H, W) bool: random dropout at grazing incidence (``grazing_probability``).

    With ``rng=None`` only the deterministic part: every pixel beyond grazing_full_deg.
    """
    c = resolve_noise_config(cfg)
    cos = incidence_cos(depth_mm, normals_cam, cam)
    if rng is None:
        return cos <= np.cos(np.radians(c.grazing_full_deg))
    out = np.zeros(cos.shape, bool)
    cand = np.flatnonzero(cos < np.cos(np.radians(c.grazing_start_deg)))  # z = 0 has cos = 1
    if cand.size:
        p = grazing_probability(np.arccos(cos.ravel()[cand]), c)
        out.ravel()[cand] = rng.random(cand.size, dtype=np.float32) < p
    return out


def material_specularity(material, cfg=None):
    """(H, W) float32 specularity per pixel from material ids via cfg.material_specularity."""
    c = resolve_noise_config(cfg)
    m = np.asarray(material)
    table = np.asarray(tuple(c.material_specularity), np.float32)
    padded = np.concatenate([[0.0], table, [0.0]]).astype(np.float32)  # id -1 (and below) and ids past the table: 0
    idx = m.astype(np.intp)
    idx += 1
    return np.take(padded, idx, mode="clip")


def _specular_hits(z, n, spec, vs, us, light_pos_cam, cam, c):
    """Blinn-Phong highlight test for the pixels (vs, us); see ``specular_invalid``."""
    f32 = np.float32
    zz = z[vs, us]
    K = cam.K_depth
    px = ((us - K[0, 2]) / K[0, 0]).astype(f32) * zz
    py = ((vs - K[1, 2]) / K[1, 1]).astype(f32) * zz
    pz = zz

    def unit(x, y, w):
        r = f32(1.0) / np.maximum(np.sqrt(x * x + y * y + w * w), f32(1e-12))
        return x * r, y * r, w * r

    nx, ny, nz = unit(*(n[vs, us, i].astype(f32) for i in range(3)))
    lp = np.asarray(light_pos_cam, np.float64)
    lx, ly, lz = unit(f32(lp[0]) - px, f32(lp[1]) - py, f32(lp[2]) - pz)
    # spec * (n.h)^k > thr  <=>  n.h > c = (thr / spec)^(1/k), h = S / |S|, S = L + V
    cmin = (f32(c.specular_threshold) / spec[vs, us]) ** f32(1.0 / c.specular_shininess)
    cmin *= cmin
    hit = np.zeros(vs.size, bool)
    for ox in (0.0, float(cam.baseline_mm)):  # left and right imager (on the x axis)
        vx, vy, vz = unit(f32(ox) - px, -py, -pz)
        sx, sy, sz = lx + vx, ly + vy, lz + vz
        ns = nx * sx + ny * sy + nz * sz
        nv = nx * vx + ny * vy + nz * vz
        # the normal facing the imager (sign of n.V), then n.S > 0 and (n.S)^2 > c^2 |S|^2
        hit |= (ns * nv > 0) & (ns * ns > cmin * (sx * sx + sy * sy + sz * sz))
    return hit


def specular_invalid(depth_mm, normals_cam, specularity, light_pos_cam, cam, cfg=None):
    """(H, W) bool: highlights of a point light (the surgical light) that saturate an imager.

    Blinn-Phong: s = specularity * max(n.h, 0)^shininess with h the half vector between the
    directions to the light and to the imager; invalid where s > specular_threshold in the left
    or the right imager. ``light_pos_cam`` (3,) mm in the depth frame; None: no highlights.
    """
    c = resolve_noise_config(cfg)
    z = _depth_array(depth_mm, cam)
    out = np.zeros(z.shape, bool)
    if light_pos_cam is None:
        return out
    spec = np.broadcast_to(np.asarray(specularity, np.float32), z.shape)
    n = _image3(normals_cam, z.shape, "normals_cam")
    # only pixels that could pass the threshold: spec * 1 > threshold
    vs, us = np.nonzero((z > 0) & (spec > c.specular_threshold))
    if vs.size == 0:
        return out
    hit = np.zeros(vs.size, bool)
    chunk = 1 << 15  # cache-sized blocks: the arithmetic below is memory bound
    for i in range(0, vs.size, chunk):
        sl = slice(i, i + chunk)
        hit[sl] = _specular_hits(z, n, spec, vs[sl], us[sl], light_pos_cam, cam, c)
    out[vs, us] = hit
    return out


def depth_edges(depth_mm, cfg=None):
    """Edge pixels (H, W) bool and the depth across the edge (H, W) float32.

    A pixel is on a depth edge when a 4-neighbour with depth differs by more than
    max(edge_jump_mm, edge_jump_rel * z); ``other`` is that neighbour's depth (largest step).
    """
    c = resolve_noise_config(cfg)
    z = _depth_array(depth_mm)
    has = z > 0
    H, W = z.shape
    # |step| to the right and downward neighbour (0 unless both have depth); each serves two directions
    right = np.subtract(z[:, 1:], z[:, :-1])
    np.abs(right, out=right)
    right *= has[:, 1:] & has[:, :-1]
    down = np.subtract(z[1:], z[:-1])
    np.abs(down, out=down)
    down *= has[1:] & has[:-1]
    best = np.zeros_like(z)
    other = z.copy()
    take = np.empty(z.shape, bool)
    # neighbours (0, +1), (0, -1), (+1, 0), (-1, 0) in this order (ties keep the earlier one);
    # pixels outside the image count as the pixel itself (no step)
    for st, me, nb in ((right, np.s_[:, :W - 1], np.s_[:, 1:]), (right, np.s_[:, 1:], np.s_[:, :W - 1]),
                       (down, np.s_[:H - 1], np.s_[1:]), (down, np.s_[1:], np.s_[:H - 1])):
        tk = take[me]
        np.greater(st, best[me], out=tk)
        np.copyto(best[me], st, where=tk)
        np.copyto(other[me], z[nb], where=tk)
    thr = np.multiply(z, np.float32(c.edge_jump_rel))
    np.maximum(thr, np.float32(c.edge_jump_mm), out=thr)
    return best > thr, other


def flying_pixels(depth_mm, rng, cfg=None):
    """Edge behaviour of stereo matching: (depth with flying pixels, invalid edge pixels).

    Each edge pixel (see ``depth_edges``) gets, with probability edge_flying_prob, a depth
    interpolated uniformly at random between its own surface and the one across the edge,
    or is dropped with probability edge_invalid_prob.
    """
    c = resolve_noise_config(cfg)
    z = _depth_array(depth_mm)
    edge, other = depth_edges(z, c)
    ie = np.flatnonzero(edge)  # random numbers for the edge pixels only, in raster order
    r = rng.random(ie.size, dtype=np.float32)
    w = rng.random(ie.size, dtype=np.float32)
    fly = r < c.edge_flying_prob
    drop = np.zeros(z.shape, bool)
    drop.ravel()[ie[~fly & (r < c.edge_flying_prob + c.edge_invalid_prob)]] = True
    out = z.copy()
    zf, fi = z.ravel()[ie[fly]], ie[fly]
    out.ravel()[fi] = zf + w[fly] * (other.ravel()[fi] - zf)
    return out, drop


def invalid_masks(depth_mm, normals_cam, cam, visible_fn, rng, cfg=None, specularity=None, light_pos_cam=None):
    """Every invalid-pixel cause as a dict of (H, W) bool masks on the exact depth.

    Keys: range, fov_band, occlusion, grazing, specular, dropout. ``rng=None`` or
    ``enabled=False`` gives the deterministic geometric masks only (grazing beyond
    grazing_full_deg; no specular, no dropout).
    """
    c = resolve_noise_config(cfg)
    z = _depth_array(depth_mm, cam)
    stochastic = c.enabled and rng is not None
    empty = np.zeros(z.shape, bool)
    m = dict(range=range_invalid(z, cam, c), fov_band=right_fov_invalid(z, cam),
             occlusion=occlusion_invalid(z, cam, visible_fn))
    m["grazing"] = (grazing_invalid(z, normals_cam, cam, rng if stochastic else None, c)
                    if normals_cam is not None else empty)
    if stochastic and specularity is not None and normals_cam is not None:
        m["specular"] = specular_invalid(z, normals_cam, specularity, light_pos_cam, cam, c)
    else:
        m["specular"] = empty
    m["dropout"] = (z > 0) & random_pixels(rng, z.shape, c.dropout_rate) if stochastic else empty
    return m


def random_pixels(rng, shape, rate):
    """(H, W) bool, each pixel True independently with probability ``rate``.

    Drawn as a Binomial(H W, rate) count of distinct pixels chosen uniformly: the same
    distribution as one uniform number per pixel, at the cost of the chosen few.
    """
    n = int(np.prod(shape))
    out = np.zeros(n, bool)
    if rate > 0 and n:
        out[rng.choice(n, size=int(rng.binomial(n, min(float(rate), 1.0))), replace=False)] = True
    return out.reshape(shape)


# --------------------------------------------------------------------------- capture


def capture_depth(render_depth, normals, material, cam, visible_fn, rng, cfg=None, light_pos_cam=None, time_s=0.0,
                  unit=None):
    """Simulated D415 depth frame from a rendered exact z-depth.

    ``render_depth`` (H, W) mm z-depth in the depth frame (0 = no hit), ``normals`` (H, W, 3)
    depth-frame normals (any orientation), ``material`` (H, W) int ids (or None) mapped through
    ``cfg.material_specularity``, ``visible_fn(origin_cam, points_cam) -> bool`` for the stereo
    occlusion test (None: skip), ``rng`` np.random.Generator, ``light_pos_cam`` (3,) mm of the
    surgical light (None: no specular spots). ``unit``: a drawn ``d415_device.D415Unit`` (None:
    the single unit of ``cfg``): its wet holes join the invalid masks, its under-surface bias and
    edge fattening change the depth before the flying pixels, its bias field replaces ``cfg``'s.
    Returns (depth_mm (H, W) float32, 0 where invalid; valid (H, W) bool).
    ``cfg.enabled=False``: exact depth with geometric invalidity only (the unit is ignored).
    """
    c = resolve_noise_config(cfg)
    z = _depth_array(render_depth, cam)
    if c.enabled and not isinstance(rng, np.random.Generator):
        raise CameraError(f"capture_depth needs an np.random.Generator when noise is enabled (got {type(rng).__name__})")
    spec = material_specularity(material, c) if material is not None else None
    masks = invalid_masks(z, normals, cam, visible_fn, rng, c, specularity=spec, light_pos_cam=light_pos_cam)
    invalid = np.zeros(z.shape, bool)
    for m in masks.values():
        invalid |= m
    if c.enabled and unit is not None:
        from mreg.sim import d415_device

        if spec is not None and normals is not None:
            invalid |= d415_device.wet_holes(z, normals, spec, unit, cam, rng, light_pos_cam)
        z_unit = d415_device.subsurface_depth(z, material, unit, cam.depth)
        z_unit, _ = d415_device.fatten_edges(z_unit, unit.edge_fattening_px, c.edge_jump_mm, c.edge_jump_rel)
        z_meas, edge_drop = flying_pixels(z_unit, rng, c)
        invalid |= edge_drop
        z_meas = apply_depth_noise(z_meas, cam, rng, c, time_s=time_s,
                                   bias_mm=d415_device.bias_field_mm(unit, cam.depth, time_s))
    elif c.enabled:
        z_meas, edge_drop = flying_pixels(z, rng, c)
        invalid |= edge_drop
        z_meas = apply_depth_noise(z_meas, cam, rng, c, time_s=time_s)
    else:
        z_meas = z.copy()
    valid = ~invalid
    valid &= z_meas > 0
    valid &= z > 0
    return np.where(valid, z_meas, np.float32(0.0)), valid


# --------------------------------------------------------------------------- alignment


_CORNERS = {"centre": (0.0, 0.0), "tl": (-0.5, -0.5), "br": (0.5, 0.5), "tr": (0.5, -0.5), "bl": (-0.5, 0.5)}


@functools.lru_cache(maxsize=8)
def _colour_rays(cam, corner):
    """Per depth pixel (H, W) float32 (A, B, C) with colour-frame point = z * (A, B, C) + t.

    The deprojected ray of a depth pixel (or one of its corners) rotated into the colour frame,
    constant per camera: an aligned frame then costs a few multiply-adds per pixel.
    """
    du, dv = _CORNERS[corner]
    Kd = cam.K_depth
    xn = ((np.arange(cam.depth.width) + du - Kd[0, 2]) / Kd[0, 0])[None, :]
    yn = ((np.arange(cam.depth.height) + dv - Kd[1, 2]) / Kd[1, 1])[:, None]
    R = cam.T_colour_depth[:3, :3]
    out = tuple((R[i, 0] * xn + R[i, 1] * yn + R[i, 2]).astype(np.float32) for i in range(3))
    for a in out:
        a.setflags(write=False)
    return out


def _project_colour(z, cam, corner):
    """(u, v, Z) float32 (H, W) in the colour image of depth pixels' corner at depth z."""
    A, B, Cz = _colour_rays(cam, corner)
    t = cam.T_colour_depth[:3, 3].astype(np.float32)
    Kc = cam.K_colour
    Z = z * Cz + t[2]
    inv = np.float32(1.0) / np.where(Z > 1e-6, Z, np.float32(np.nan))
    u = (z * A + t[0]) * inv * np.float32(Kc[0, 0]) + np.float32(Kc[0, 2])
    v = (z * B + t[1]) * inv * np.float32(Kc[1, 1]) + np.float32(Kc[1, 2])
    return u, v, Z


@functools.lru_cache(maxsize=8)
def _ray_half_extents(cam):
    """Per depth pixel (H, W) float32 half-extents (hx, hy) of its colour footprint per unit s = z/Zc.

    From the Jacobian of the depth -> colour pixel map at constant depth:
    du_c/du_d = s (fx_c/fx_d) (R00 - x R20), du_c/dv_d = s (fx_c/fy_d) (R01 - x R21) (likewise
    for v_c), with x = X/Z of the pixel's ray rotated into the colour frame (translation left out;
    ``_footprint_boxes`` adds a bound for it). Also the largest |X/Z|, |Y/Z| over the image.
    """
    A, B, Cz = _colour_rays(cam, "centre")
    R = cam.T_colour_depth[:3, :3]
    Kc, Kd = cam.K_colour, cam.K_depth
    x, y = A / Cz, B / Cz
    hx = 0.5 * Kc[0, 0] * (np.abs(R[0, 0] - x * R[2, 0]) / Kd[0, 0] + np.abs(R[0, 1] - x * R[2, 1]) / Kd[1, 1])
    hy = 0.5 * Kc[1, 1] * (np.abs(R[1, 0] - y * R[2, 0]) / Kd[0, 0] + np.abs(R[1, 1] - y * R[2, 1]) / Kd[1, 1])
    out = (hx.astype(np.float32), hy.astype(np.float32))
    for o in out:
        o.setflags(write=False)
    return out + (float(np.abs(x).max()), float(np.abs(y).max()))


def _footprint_boxes(z, has, cam, margin_px=1e-3):
    """Colour pixel index ranges [x0, x1] x [y0, y1] (float32 (H, W)) covered by each depth pixel,
    and the pixel's colour-frame z (float32 (H, W); NaN ranges where the point is behind).

    The footprint is the depth pixel's square mapped through the (linearised) depth -> colour
    pixel map at the pixel's depth: centre (u, v) plus the bounding box of the Jacobian-mapped
    square (``_ray_half_extents`` times s = z/Zc), widened by a bound on the translation's effect
    on the Jacobian and by ``margin_px``, so neighbouring footprints overlap rather than leave
    hairline gaps. A colour pixel centre c is covered when u - h <= c < u + h. The second-order
    error of the linearisation over one pixel is ~ (0.5 / f)^2 of a pixel. In-place arithmetic:
    fresh (H, W) temporaries dominate the cost.
    """
    f32 = np.float32
    A, B, Cz = _colour_rays(cam, "centre")
    hxr, hyr, xmax, ymax = _ray_half_extents(cam)
    T = cam.T_colour_depth
    R, t = T[:3, :3], T[:3, 3]
    Kc, Kd = cam.K_colour, cam.K_depth
    zc = np.multiply(z, Cz)
    zc += f32(t[2])
    iZ = np.where(zc > 1e-6, zc, f32(np.nan))
    zmin = float(np.nanmin(np.where(has, iZ, f32(np.nan)))) if has.any() else np.nan
    np.divide(f32(1.0), iZ, out=iZ)
    s = np.multiply(z, iZ)
    # |x - x_ray| <= (|t0| + |x| |t2|) / Zc: its effect on the Jacobian terms, bounded over the image
    ex = ey = 0.0
    if np.isfinite(zmin) and zmin > 0 and (t[0] or t[1] or t[2]):
        dx = (abs(t[0]) + (xmax + 1) * abs(t[2])) / zmin
        dy = (abs(t[1]) + (ymax + 1) * abs(t[2])) / zmin
        lip = abs(R[2, 0]) / Kd[0, 0] + abs(R[2, 1]) / Kd[1, 1]
        ex, ey = 0.5 * Kc[0, 0] * lip * dx, 0.5 * Kc[1, 1] * lip * dy
    hx = np.add(hxr, f32(ex))
    hx *= s
    hx += f32(margin_px)
    hy = np.add(hyr, f32(ey))
    hy *= s
    hy += f32(margin_px)
    u = np.multiply(z, A)
    u += f32(t[0])
    u *= iZ
    u *= f32(Kc[0, 0])
    u += f32(Kc[0, 2])
    v = np.multiply(z, B)
    v += f32(t[1])
    v *= iZ
    v *= f32(Kc[1, 1])
    v += f32(Kc[1, 2])
    x0 = np.subtract(u, hx)
    np.ceil(x0, out=x0)
    y0 = np.subtract(v, hy)
    np.ceil(y0, out=y0)
    x1, y1 = u, v
    x1 += hx
    np.ceil(x1, out=x1)
    x1 -= f32(1.0)
    y1 += hy
    np.ceil(y1, out=y1)
    y1 -= f32(1.0)
    return x0, y0, x1, y1, zc


def align_depth_to_colour(depth_mm, cam, footprint="half_open"):
    """Depth re-sampled on the colour grid, as ``rs.align(rs.stream.color)``.

    Each valid depth pixel's footprint (its corners at +-0.5 px) is deprojected with the depth
    intrinsics, moved by ``T_colour_depth``, projected with the colour intrinsics, and every
    colour pixel inside it gets the point's colour-frame z; overlaps keep the nearest (z-buffer).
    ``footprint="half_open"`` fills the colour pixel centres c with u0 <= c < u1 of the
    footprint's bounding box (``_footprint_boxes``: footprints tile without gaps, and identity
    extrinsics with equal intrinsics is exactly the identity); ``"librealsense"`` maps the top-left and
    bottom-right corners only and rounds as librealsense does, int(u0 + 0.5) .. int(u1 + 0.5)
    inclusive (one extra row/column per footprint; footprints leaving the image are dropped).
    Returns (depth_aligned_mm (Hc, Wc) float32, 0 where no depth landed; valid (Hc, Wc) bool).
    """
    z = _depth_array(depth_mm, cam)
    if footprint not in ("half_open", "librealsense"):
        raise CameraError(f"footprint must be 'half_open' or 'librealsense'; got {footprint!r}")
    Hc, Wc = cam.colour.height, cam.colour.width
    out = np.full(Hc * Wc + 1, np.inf, np.float32)
    has = z > 0
    if has.any():
        with np.errstate(invalid="ignore"):
            if footprint == "librealsense":
                u0, v0, _ = _project_colour(z, cam, "tl")
                u1, v1, _ = _project_colour(z, cam, "br")
                x0, y0 = np.trunc(u0 + 0.5), np.trunc(v0 + 0.5)
                x1, y1 = np.trunc(u1 + 0.5), np.trunc(v1 + 0.5)
                _, _, zc = _project_colour(z, cam, "centre")  # z of the pixel's own point, colour frame
                ok = has & (zc > 1e-6) & (x0 >= 0) & (y0 >= 0) & (x1 < Wc) & (y1 < Hc)
            else:  # NaN boxes where zc <= 0; boxes are clipped to the image below
                x0, y0, x1, y1, zc = _footprint_boxes(z, has, cam)
                ok = has & (zc > 1e-6) & (x1 >= 0) & (y1 >= 0) & (x0 < Wc) & (y0 < Hc)
            # no gathers on the (mostly valid) full grid: rejected pixels write to a dummy slot
            x0 = np.maximum(x0, 0, out=x0).astype(np.int32)
            y0 = np.maximum(y0, 0, out=y0).astype(np.int32)
            nx = np.minimum(x1, Wc - 1, out=x1).astype(np.int32)
            ny = np.minimum(y1, Hc - 1, out=y1).astype(np.int32)
        nx -= x0
        nx += 1
        ny -= y0
        ny += 1
        ok &= (nx > 0) & (ny > 0)  # footprints holding no pixel centre write nothing
        base = y0
        base *= np.int32(Wc)
        base += x0
        base[~ok] = Hc * Wc  # the dummy slot
        base, zc, nx, ny, ok = base.ravel(), zc.ravel(), nx.ravel(), ny.ravel(), ok.ravel()
        np.minimum.at(out, base, zc)  # offset (0, 0): every footprint holding a pixel centre
        multi = np.flatnonzero(ok & ((nx > 1) | (ny > 1)))  # footprints over several centres
        if multi.size:
            base, zc, nx, ny = base[multi], zc[multi], nx[multi], ny[multi]
            for dy in range(int(ny.max())):
                for dx in range(int(nx.max())):
                    if dx == 0 and dy == 0:
                        continue
                    sel = np.flatnonzero((nx > dx) & (ny > dy))
                    if sel.size:
                        np.minimum.at(out, base[sel] + np.int32(dy * Wc + dx), zc[sel])
    out = out[:-1].reshape(Hc, Wc)
    valid = out < np.inf
    out[~valid] = 0.0
    return out, valid


def colour_point_map(depth_aligned_mm, cam):
    """Point map (Hc, Wc, 3) float32 mm in the colour frame from aligned depth (0 -> (0, 0, 0))."""
    d = np.asarray(depth_aligned_mm, np.float32)
    if d.shape != (cam.colour.height, cam.colour.width):
        raise CameraError(f"aligned depth shape {d.shape} does not match the colour mode "
                          f"{cam.colour.width}x{cam.colour.height}")
    return deproject_depth(d, cam.K_colour).astype(np.float32)
