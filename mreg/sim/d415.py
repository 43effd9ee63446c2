"""The Intel RealSense D415 as the simulator sees it: modes, intrinsics, extrinsics, the depth capture, alignment.

Pure NumPy/OpenCV functions, seeded with ``np.random.Generator``. Every parameter,
its default, formula and source is listed in ``data_specs/d415.md``. The noise model is
``mreg.sim.d415_noise``, the invalid-pixel models ``mreg.sim.d415_invalid``, the drawn
population of units ``mreg.sim.d415_device``.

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

import numpy as np

from mreg.geometry.camera import deproject_depth, intrinsics_matrix
from mreg.geometry.se3_np import so3_exp
from mreg.sim.d415_invalid import flying_pixels, invalid_masks, material_specularity
from mreg.sim.d415_noise import CameraError, apply_depth_noise, axial_rms_mm, check_depth, resolve_noise_config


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
    z = check_depth(render_depth, cam)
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
    z = check_depth(depth_mm, cam)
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
