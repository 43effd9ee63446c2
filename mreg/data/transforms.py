"""Point-map-aware augmentation: pure, jit- and vmap-able functions on samples.

A *sample* is a dict of arrays sharing the image size (H, W):

- ``xyz``   (H, W, 3) float32, camera-frame points in mm; invalid pixels hold exactly (0, 0, 0)
- ``valid`` (H, W) bool
- ``label`` (H, W) uint8 class ids (``mreg.io.frames.LABELS``) or a float femur mask
- optional ``rgb`` (H, W, 3) uint8 or float, ``normals`` (H, W, 3)
- optional ``centre`` (2,) float (row, col) in this sample's pixels
- optional ``origin`` (2,) int32 (row, col) of this sample's pixel (0, 0) in the image it was
  cropped from (set and accumulated by :func:`crop` / :func:`random_crop`)

Rules for keys: ``xyz`` and ``normals`` are *vector* keys (their values change with a flip or
rotation); ``centre`` is a *coordinate* key (it moves with the pixels); ``origin`` is passed
through; any other array whose leading two dims are (H, W) is moved with the pixels unchanged in
value; anything else is passed through.

Pixel/point consistency (see data_specs/models.md, "Augmentation"). A crop whose pixel (0, 0) is
pixel (r0, c0) of a camera with intrinsics K is, in its own pixel coordinates, a camera with
principal point (cx - c0, cy - r0): its pixel (u, v) holds a point that projects to (u, v). A
transform maps the crop to a new image whose values project onto their *new* pixel positions under
``transformed_intrinsics(K, origin, size, transform)``:

- ``hflip`` (W-wide): pixel u -> W-1-u and x -> -x; then fx(-x)/z + cx' = W-1-u needs
  cx' = W-1-(cx-c0). fy, cy unchanged.
- ``vflip`` (H-tall): v -> H-1-v, y -> -y, cy' = H-1-(cy-r0).
- ``rot90`` (k=1, ``jnp.rot90`` counter-clockwise on the displayed image): new pixel
  (row i, col j) = old (row j, col W-1-i); the points rotate about the camera z axis as
  (x, y) -> (y, -x); the new camera has fx' = fy, fy' = fx, cx' = cy-r0, cy' = W-1-(cx-c0) and the
  image becomes (W, H).
- ``rot270`` (k=-1 = 3): new (i, j) = old (H-1-j, i); (x, y) -> (-y, x); fx' = fy, fy' = fx,
  cx' = H-1-(cy-r0), cy' = cx-c0.
- ``rot180`` (k=2) = hflip then vflip.
- ``scale`` (xyz * s): x/z and y/z are unchanged, so K is unchanged.

With the focal lengths swapped as above, the rotations are exact. A consumer that keeps the
original (fx, fy) after a rotation is off by the focal ratio fy/fx (about 1 + 1e-3 on a D415,
whose fx ~ fy), i.e. sub-pixel over a 128-160 px crop.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax


class TransformError(ValueError):
    """A sample or an argument that a transform cannot use (wrong shape, missing key, ...)."""


VECTOR_KEYS = ("xyz", "normals")
COORD_KEYS = ("centre",)
PASS_KEYS = ("origin",)
FEMUR_ID = 1


# ----------------------------------------------------------------------------- helpers

def _hw(sample):
    if "valid" not in sample:
        raise TransformError(f"sample has no 'valid' key (keys: {sorted(sample)})")
    v = sample["valid"]
    if v.ndim != 2:
        raise TransformError(f"'valid' must be (H, W), got shape {v.shape} (batch with jax.vmap)")
    return v.shape


def _is_pixel_array(a, hw):
    return hasattr(a, "ndim") and a.ndim >= 2 and tuple(a.shape[:2]) == tuple(hw)


def _cfg_get(cfg, name, default):
    if cfg is None:
        return default
    try:
        return cfg.get(name, default)
    except AttributeError:
        return getattr(cfg, name, default)


def _zero_invalid(sample):
    """Force invalid pixels of vector keys to exactly +0.0 (a sign flip would give -0.0)."""
    valid = sample["valid"]
    for k in VECTOR_KEYS:
        if k in sample:
            sample[k] = jnp.where(valid[..., None], sample[k], jnp.zeros((), sample[k].dtype))
    return sample


def _map_sample(sample, pixel_fn, vector_fn, coord_fn):
    """Apply pixel_fn to pixel arrays, vector_fn(values) to vector keys, coord_fn to coord keys."""
    hw = _hw(sample)
    out = {}
    for k, a in sample.items():
        if k in PASS_KEYS:
            out[k] = a
        elif k in COORD_KEYS:
            out[k] = coord_fn(jnp.asarray(a, jnp.float32))
        elif k in VECTOR_KEYS:
            if not _is_pixel_array(a, hw) or a.shape[-1] != 3:
                raise TransformError(f"key {k!r} must be (H, W, 3) = {hw + (3,)}, got {a.shape}")
            out[k] = vector_fn(pixel_fn(a))
        elif _is_pixel_array(a, hw):
            out[k] = pixel_fn(a)
        else:
            out[k] = a
    return _zero_invalid(out)


def femur_target(label):
    """Femur mask as float32 (H, W) in [0, 1]: ``label == 1`` for integer class ids, else as is."""
    label = jnp.asarray(label)
    if jnp.issubdtype(label.dtype, jnp.integer) or label.dtype == jnp.bool_:
        if label.dtype == jnp.bool_:
            return label.astype(jnp.float32)
        return (label == FEMUR_ID).astype(jnp.float32)
    return label.astype(jnp.float32)


# ----------------------------------------------------------------------------- crops

def label_centre(label, valid):
    """Centre (row, col) float32 (2,) of the valid femur pixels, and whether there are any.

    ``label`` (H, W) class ids (femur = 1) or a float mask (> 0.5 is femur). Returns
    ``(centre, ok)``; with no femur pixel, ``centre`` is the image centre and ``ok`` is False.
    This is the localiser's target (in the pixels of the image ``label`` belongs to).
    """
    m = (femur_target(label) > 0.5) & jnp.asarray(valid, bool)
    H, W = m.shape
    rows, cols = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32),
                              indexing="ij")
    n = jnp.sum(m)
    mf = m.astype(jnp.float32)
    safe = jnp.maximum(n, 1).astype(jnp.float32)
    c = jnp.stack([jnp.sum(rows * mf) / safe, jnp.sum(cols * mf) / safe])
    default = jnp.array([(H - 1) / 2.0, (W - 1) / 2.0], jnp.float32)
    ok = n > 0
    return jnp.where(ok, c, default), ok


def _slice_sample(sample, origin_rc, size, pad):
    """Cut a size x size window with top-left ``origin_rc`` (traced int32) out of every pixel array."""
    hw = _hw(sample)
    out = {}
    for k, a in sample.items():
        if k in PASS_KEYS or k in COORD_KEYS:
            continue
        if _is_pixel_array(a, hw):
            a = jnp.asarray(a)
            if pad:
                widths = [(size, size), (size, size)] + [(0, 0)] * (a.ndim - 2)
                a = jnp.pad(a, widths)  # zeros: xyz (0,0,0), valid False, label 0 (background)
                start = origin_rc + size
            else:
                start = origin_rc
            starts = (start[0], start[1]) + (0,) * (a.ndim - 2)
            out[k] = lax.dynamic_slice(a, starts, (size, size) + a.shape[2:])
        else:
            out[k] = a
    prev = jnp.asarray(sample.get("origin", jnp.zeros(2, jnp.int32)), jnp.int32)
    out["origin"] = prev + origin_rc
    for k in COORD_KEYS:
        if k in sample:
            out[k] = jnp.asarray(sample[k], jnp.float32) - origin_rc.astype(jnp.float32)
    return out


def crop(sample, centre_rc, size, mode="clamp"):
    """size x size window of ``sample`` centred at ``centre_rc`` (row, col), traced; size static.

    The window's top-left pixel is ``round(centre) - size // 2`` (so for even sizes the centre
    pixel is at (size//2, size//2) of the crop).

    ``mode='clamp'`` (default): the window is shifted to lie inside the image (as
    ``lax.dynamic_slice`` does), so every crop pixel is a real image pixel; the image must be at
    least ``size`` in both dims. ``mode='pad'``: the window stays centred and any part outside
    the image is filled with zeros: xyz (0, 0, 0), valid False, label 0 (background), rgb 0.
    Either way ``out['origin']`` holds the (row, col) of crop pixel (0, 0) in the input image
    (added to any existing origin), and a ``centre`` key is moved into crop coordinates.
    """
    H, W = _hw(sample)
    size = int(size)
    if mode not in ("clamp", "pad"):
        raise TransformError(f"crop mode must be 'clamp' or 'pad', got {mode!r}")
    if mode == "clamp" and (H < size or W < size):
        raise TransformError(f"crop size {size} larger than image {H}x{W} (use mode='pad')")
    c = jnp.round(jnp.asarray(centre_rc, jnp.float32)).astype(jnp.int32)
    origin = c - size // 2
    if mode == "clamp":
        origin = jnp.clip(origin, 0, jnp.array([H - size, W - size], jnp.int32))
    return _slice_sample(sample, origin, size, pad=(mode == "pad"))


def random_crop(sample, key, size=128):
    """Uniformly random size x size window inside the sample (e.g. 128 from the 160 window)."""
    H, W = _hw(sample)
    size = int(size)
    if H < size or W < size:
        raise TransformError(f"random crop size {size} larger than sample {H}x{W}")
    kr, kc = jax.random.split(key)
    r0 = jax.random.randint(kr, (), 0, H - size + 1)
    c0 = jax.random.randint(kc, (), 0, W - size + 1)
    return _slice_sample(sample, jnp.stack([r0, c0]).astype(jnp.int32), size, pad=False)


# ----------------------------------------------------------------------------- geometric

def hflip(sample):
    """Mirror columns and negate x (a left knee from a right one). Involution."""
    H, W = _hw(sample)
    return _map_sample(sample, lambda a: a[:, ::-1],
                       lambda p: p * jnp.array([-1.0, 1.0, 1.0], p.dtype),
                       lambda c: jnp.stack([c[0], (W - 1) - c[1]]))


def vflip(sample):
    """Mirror rows and negate y. Involution."""
    H, W = _hw(sample)
    return _map_sample(sample, lambda a: a[::-1],
                       lambda p: p * jnp.array([1.0, -1.0, 1.0], p.dtype),
                       lambda c: jnp.stack([(H - 1) - c[0], c[1]]))


def _rot_points(p, k):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    if k == 1:
        return jnp.stack([y, -x, z], -1)
    if k == 2:
        return jnp.stack([-x, -y, z], -1)
    if k == 3:
        return jnp.stack([-y, x, z], -1)
    return p


def rot90(sample, k=1):
    """Rotate pixels by k*90 deg (``jnp.rot90`` sense) and the points about the camera z axis.

    ``k`` is a static int (any integer; taken mod 4; +-1 as the paper). k=1 maps pixel
    (row, col) -> (W-1-col, row) and (x, y) -> (y, -x); an (H, W) sample becomes (W, H).
    """
    k = int(k) % 4
    H, W = _hw(sample)
    if k == 0:
        return _zero_invalid(dict(sample))

    def coord(c):
        r, col = c[0], c[1]
        if k == 1:
            return jnp.stack([(W - 1) - col, r])
        if k == 2:
            return jnp.stack([(H - 1) - r, (W - 1) - col])
        return jnp.stack([col, (H - 1) - r])

    return _map_sample(sample, lambda a: jnp.rot90(a, k, axes=(0, 1)),
                       lambda p: _rot_points(p, k), coord)


def scale_jitter(sample, s):
    """Multiply the point values by ``s`` (traced scalar, e.g. in [0.9, 1.1]); projections unchanged."""
    out = dict(sample)
    for k in ("xyz",):
        out[k] = sample[k] * jnp.asarray(s, sample[k].dtype)
    return _zero_invalid(out)


# ----------------------------------------------------------------------------- intrinsics

_TRANSFORM_NAMES = ("identity", "hflip", "vflip", "rot90", "rot180", "rot270", "rot-90", "scale")


def transformed_intrinsics(K, crop_origin, crop_size, transform):
    """Intrinsics (3, 3) float64 of a transformed crop, in the crop's own pixel coordinates.

    ``K`` the full image's intrinsics; ``crop_origin`` (row, col) of the crop's pixel (0, 0) in
    the full image; ``crop_size`` int or (H, W) of the crop *before* the transform; ``transform``
    a name in ('identity', 'hflip', 'vflip', 'rot90', 'rot180', 'rot270' = 'rot-90', 'scale') or a
    sequence of names applied in order. Pixel (u, v) of the transformed crop holds a point that
    projects to (u, v) under the returned matrix (see the module docstring for the derivation).
    """
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise TransformError(f"K must be 3x3, got {K.shape}")
    r0, c0 = (float(x) for x in np.asarray(crop_origin).reshape(2))
    H, W = (int(crop_size), int(crop_size)) if np.ndim(crop_size) == 0 else (int(crop_size[0]), int(crop_size[1]))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] - c0, K[1, 2] - r0
    names = [transform] if isinstance(transform, str) else list(transform)
    for t in names:
        if t not in _TRANSFORM_NAMES:
            raise TransformError(f"unknown transform {t!r}; known: {_TRANSFORM_NAMES}")
        if t == "hflip":
            cx = W - 1 - cx
        elif t == "vflip":
            cy = H - 1 - cy
        elif t == "rot180":
            cx, cy = W - 1 - cx, H - 1 - cy
        elif t == "rot90":
            fx, fy, cx, cy = fy, fx, cy, W - 1 - cx
            H, W = W, H
        elif t in ("rot270", "rot-90"):
            fx, fy, cx, cy = fy, fx, H - 1 - cy, cx
            H, W = W, H
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def transformed_principal_point(K, crop_origin, crop_size, transform):
    """(cx', cy') of a transformed crop in its own pixels; see :func:`transformed_intrinsics`."""
    Kt = transformed_intrinsics(K, crop_origin, crop_size, transform)
    return np.array([Kt[0, 2], Kt[1, 2]])


# ----------------------------------------------------------------------------- photometric

_LUMA = (0.299, 0.587, 0.114)


def to_float_rgb(rgb):
    """RGB as float32 in [0, 1] (uint8 is divided by 255; floats are taken as already in [0, 1])."""
    rgb = jnp.asarray(rgb)
    if rgb.dtype == jnp.uint8:
        return rgb.astype(jnp.float32) / 255.0
    return rgb.astype(jnp.float32)


def _gray(rgb, channel_axis=-1):
    # the weighted sum written out channel by channel: XLA's CPU backend reduces a minor axis of
    # size 3 slowly, and the photometric jitter is a fair part of a localiser train step
    r, g, b = (jnp.take(rgb, i, axis=channel_axis) for i in range(3))
    return jnp.expand_dims(r * _LUMA[0] + g * _LUMA[1] + b * _LUMA[2], channel_axis)


def adjust_brightness(rgb, delta):
    """rgb + delta, clipped to [0, 1] (float rgb in [0, 1])."""
    return jnp.clip(rgb + delta, 0.0, 1.0)


def adjust_contrast(rgb, factor, channel_axis=-1):
    """Scale the deviation from the image's mean grey level by ``factor``; clipped to [0, 1]."""
    m = jnp.mean(_gray(rgb, channel_axis))
    return jnp.clip((rgb - m) * factor + m, 0.0, 1.0)


def adjust_saturation(rgb, factor, channel_axis=-1):
    """Scale each pixel's deviation from its grey value by ``factor`` (0 = greyscale); clipped."""
    g = _gray(rgb, channel_axis)
    return jnp.clip((rgb - g) * factor + g, 0.0, 1.0)


def photometric_jitter(rgb, key, brightness=0.15, contrast=0.2, saturation=0.3, channel_axis=-1):
    """Random brightness (+-b), contrast (x[1-c, 1+c]) and saturation (x[1-s, 1+s]) -> float [0, 1].

    ``channel_axis`` says where the three colour channels are (-1: (H, W, 3); 0: (3, H, W) planes,
    several times faster on XLA's CPU backend)."""
    rgb = to_float_rgb(rgb)
    kb, kc, ks = jax.random.split(key, 3)
    u = lambda k, a: jax.random.uniform(k, (), jnp.float32, -a, a)
    rgb = adjust_brightness(rgb, u(kb, brightness))
    rgb = adjust_contrast(rgb, 1.0 + u(kc, contrast), channel_axis)
    return adjust_saturation(rgb, 1.0 + u(ks, saturation), channel_axis)


def flip_rgb_target(rgb, centre_rc, horizontal, channel_axis=-1):
    """Mirror an RGB image and move its target (row, col) with it. ``horizontal`` static;
    ``channel_axis`` -1 for (H, W, 3), 0 for (3, H, W) planes."""
    row_axis = 1 if channel_axis == 0 else 0
    H, W = rgb.shape[row_axis:row_axis + 2]
    c = jnp.asarray(centre_rc, jnp.float32)
    if horizontal:
        return jnp.flip(rgb, row_axis + 1), jnp.stack([c[0], (W - 1) - c[1]])
    return jnp.flip(rgb, row_axis), jnp.stack([(H - 1) - c[0], c[1]])


def similarity_matrix(scale, angle_rad):
    """(2, 2) matrix ``scale * R(angle)`` acting on (row, col) offsets; positive angles turn the
    displayed image counter-clockwise (row down, col right)."""
    c, s = jnp.cos(angle_rad), jnp.sin(angle_rad)
    return scale * jnp.array([[c, -s], [s, c]], jnp.float32)


def warp_rgb_target(rgb, centre_rc, scale, angle_rad, shift_rc):
    """Warp an image by a similarity about its centre and move the target (row, col) with it.

    A point p (row, col) of the input goes to ``A (p - m) + m + shift_rc`` with ``A =
    similarity_matrix(scale, angle_rad)`` and m = ((H-1)/2, (W-1)/2), the image centre; the output
    is sampled bilinearly at the inverse image of each pixel, edges replicated outward. ``rgb``
    (H, W, C) float; ``scale`` > 0 (> 1 zooms in); ``shift_rc`` (2,) pixels. Returns (image (H, W,
    C) float32, target (2,) float32). Identity parameters return the input (to float rounding).
    """
    planes, target = _warp_planes_target(jnp.moveaxis(jnp.asarray(rgb, jnp.float32), -1, 0),
                                         centre_rc, scale, angle_rad, shift_rc)
    return jnp.moveaxis(planes, 0, -1), target


def _warp_planes_target(planes, centre_rc, scale, angle_rad, shift_rc):
    """``warp_rgb_target`` on channel-first planes (C, H, W): one flat gather per bilinear corner
    serves every channel (about 30 ms for a batch of 16 177x313 images on this CPU)."""
    C, H, W = planes.shape
    m = jnp.array([(H - 1) / 2.0, (W - 1) / 2.0], jnp.float32)
    scale, angle_rad = jnp.asarray(scale, jnp.float32), jnp.asarray(angle_rad, jnp.float32)
    A = similarity_matrix(scale, angle_rad)
    A_inv = similarity_matrix(1.0 / scale, -angle_rad)
    t = jnp.asarray(shift_rc, jnp.float32)
    rr, cc = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    q_r, q_c = rr - m[0] - t[0], cc - m[1] - t[1]
    r = jnp.clip(A_inv[0, 0] * q_r + A_inv[0, 1] * q_c + m[0], 0.0, H - 1.0)
    c = jnp.clip(A_inv[1, 0] * q_r + A_inv[1, 1] * q_c + m[1], 0.0, W - 1.0)
    r0 = jnp.clip(jnp.floor(r), 0, max(H - 2, 0)).astype(jnp.int32)  # r0 + 1 stays inside (H > 1)
    c0 = jnp.clip(jnp.floor(c), 0, max(W - 2, 0)).astype(jnp.int32)
    fr, fc = r - r0, c - c0
    dr = W if H > 1 else 0  # flat offsets of the lower and right neighbours
    dc = 1 if W > 1 else 0
    flat = planes.reshape(C, H * W)
    i00 = (r0 * W + c0).reshape(-1)
    at = lambda i: flat.at[:, i].get(mode="promise_in_bounds").reshape(C, H, W)
    out = ((1 - fr) * ((1 - fc) * at(i00) + fc * at(i00 + dc))
           + fr * ((1 - fc) * at(i00 + dr) + fc * at(i00 + dr + dc)))
    target = A @ (jnp.asarray(centre_rc, jnp.float32) - m) + m + t
    return out, target


# ----------------------------------------------------------------------------- composed

DEFAULT_SEGMENTER_AUG = dict(crop_size=128, hflip_prob=0.5, vflip_prob=0.5, rot_ks=(0, 1, 3),
                             scale_min=0.9, scale_max=1.1)
# geometry beyond the flips is off by default (shift_px = rot_deg = 0, scale 1): configs written
# before it existed resume and re-run unchanged; mreg/configs/train_localiser.py turns it on
DEFAULT_LOCALISER_AUG = dict(hflip_prob=0.5, vflip_prob=0.5, brightness=0.15, contrast=0.2,
                             saturation=0.3, shift_px=0.0, scale_min=1.0, scale_max=1.0, rot_deg=0.0)


def _where_tree(cond, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def augment_segmenter(sample, key, cfg=None, return_params=False):
    """Random crop (to ``crop_size``; None/0 = keep), h/v flips, a rotation k in ``rot_ks``, scale.

    ``cfg`` a dict/ConfigDict with the keys of ``DEFAULT_SEGMENTER_AUG`` (missing keys take those
    defaults); it must be static: jit with a closure, ``jax.jit(lambda s, k: augment_segmenter(s,
    k, cfg))``. The sample must be square after the crop when ``rot_ks`` holds odd k. Order: crop,
    hflip, vflip, rot90(k), scale. With ``return_params`` also returns
    ``{'hflip', 'vflip', 'k', 'scale'}`` (traced) so a caller can rebuild the transformed K.
    """
    g = lambda n: _cfg_get(cfg, n, DEFAULT_SEGMENTER_AUG[n])
    kc, kh, kv, kr, ks = jax.random.split(key, 5)
    size = g("crop_size")
    H, W = _hw(sample)
    sample = dict(sample)
    if "origin" not in sample:
        sample["origin"] = jnp.zeros(2, jnp.int32)
    if size and (int(size) < H or int(size) < W):
        sample = random_crop(sample, kc, int(size))
    do_h = jax.random.uniform(kh) < g("hflip_prob")
    do_v = jax.random.uniform(kv) < g("vflip_prob")
    sample = _where_tree(do_h, hflip(sample), _zero_invalid(dict(sample)))
    sample = _where_tree(do_v, vflip(sample), sample)
    ks_list = tuple(int(k) % 4 for k in g("rot_ks"))
    H2, W2 = _hw(sample)
    if any(k % 2 for k in ks_list) and H2 != W2:
        raise TransformError(f"rotation by +-90 deg needs a square sample, got {H2}x{W2}")
    idx = jax.random.randint(kr, (), 0, len(ks_list))
    branches = [(lambda kk: (lambda s: rot90(s, kk)))(k) for k in ks_list]
    sample = lax.switch(idx, branches, sample) if len(branches) > 1 else branches[0](sample)
    s = jax.random.uniform(ks, (), jnp.float32, g("scale_min"), g("scale_max"))
    sample = scale_jitter(sample, s)
    if return_params:
        return sample, {"hflip": do_h, "vflip": do_v, "k": jnp.asarray(ks_list)[idx], "scale": s}
    return sample


def augment_localiser(rgb, centre_rc, key, cfg=None):
    """Random h/v flips, photometric jitter and a random similarity warp of a localiser input.

    Applied in that order; the target moves with every geometric step. The warp
    (:func:`warp_rgb_target`) draws a shift uniform in +-``shift_px`` per axis (input pixels), a
    scale uniform in [``scale_min``, ``scale_max``] and a rotation uniform in +-``rot_deg``
    degrees; it is skipped (traced away) when all three are off. ``rgb`` (H, W, 3) uint8 or float
    in [0, 1]; ``centre_rc`` (2,) the target (row, col). Returns (rgb float32 in [0, 1], centre (2,) float32). ``cfg`` keys as
    ``DEFAULT_LOCALISER_AUG``; static (close over it when jitting).
    """
    g = lambda n: _cfg_get(cfg, n, DEFAULT_LOCALISER_AUG[n])
    kh, kv, kp = jax.random.split(key, 3)
    kw = jax.random.fold_in(key, 3)  # the warp's own stream: flips and jitter draw as before
    planes = jnp.moveaxis(to_float_rgb(rgb), -1, 0)  # (3, H, W): see _warp_planes_target
    c = jnp.asarray(centre_rc, jnp.float32)
    do_h = jax.random.uniform(kh) < g("hflip_prob")
    do_v = jax.random.uniform(kv) < g("vflip_prob")
    planes, c = _where_tree(do_h, flip_rgb_target(planes, c, True, channel_axis=0), (planes, c))
    planes, c = _where_tree(do_v, flip_rgb_target(planes, c, False, channel_axis=0), (planes, c))
    # the jitter before the warp: XLA fuses the warp's gathers into a jitter that follows them, and
    # a batch's augmentation then takes ~130 ms instead of ~50; the two commute up to the clipping
    # and the warp's replicated edges
    planes = photometric_jitter(planes, kp, g("brightness"), g("contrast"), g("saturation"), channel_axis=0)
    shift, rot = float(g("shift_px")), float(g("rot_deg"))
    s_lo, s_hi = float(g("scale_min")), float(g("scale_max"))
    if not 0.0 < s_lo <= s_hi:
        raise TransformError(f"augment.scale_min/scale_max must satisfy 0 < min <= max, got {s_lo}, {s_hi}")
    if shift < 0 or rot < 0:
        raise TransformError(f"augment.shift_px and rot_deg must be >= 0, got {shift}, {rot}")
    if shift > 0 or rot > 0 or s_lo != 1.0 or s_hi != 1.0:
        kt, ks, ka = jax.random.split(kw, 3)
        t = jax.random.uniform(kt, (2,), jnp.float32, -shift, shift)
        s = jax.random.uniform(ks, (), jnp.float32, s_lo, s_hi)
        a = jnp.deg2rad(jax.random.uniform(ka, (), jnp.float32, -rot, rot))
        planes, c = _warp_planes_target(planes, c, s, a, t)
    return jnp.moveaxis(planes, 0, -1), c
