"""The D415's invalid pixels: geometric (disparity search range, maximum range, the left band the
right imager does not see, stereo occlusion) and photometric or matching failures (grazing angles,
specular spots, depth edges with flying pixels, random dropout).

Pure NumPy/OpenCV functions, seeded with ``np.random.Generator``; parameters in
``d415_noise.default_noise_config`` and ``data_specs/d415.md``.
"""

from __future__ import annotations

import numpy as np

from mreg.geometry.camera import deproject_depth
from mreg.sim.blocks import block_rows, hit_column_span
from mreg.sim.d415_noise import CameraError, check_depth, check_image3, resolve_noise_config


# --------------------------------------------------------------------------- invalid pixels


def range_invalid(depth_mm, cam, cfg=None):
    """(H, W) bool: outside the disparity window [MinZ, MaxZ(shift)] or beyond max_range_mm."""
    c = resolve_noise_config(cfg)
    z = check_depth(depth_mm, cam)
    has = z > 0
    return has & ((z < cam.min_z_mm) | (z > min(c.max_range_mm, cam.max_z_disparity_mm)))


def right_fov_invalid(depth_mm, cam):
    """(H, W) bool: points the right imager cannot see because they fall left of its image.

    The D4xx 'invalid depth band' at the left edge: u_right = u - fx*B/z < -0.5.
    """
    z = check_depth(depth_mm, cam)
    has = z > 0
    u = np.arange(z.shape[1], dtype=np.float32)[None, :]
    disp = np.where(has, np.float32(cam.focal_baseline) / np.where(has, z, 1.0), 0.0)
    return has & (u - disp < -0.5)


def occlusion_invalid(depth_mm, cam, visible_fn):
    """(H, W) bool: surface points not visible from the right imager (stereo occlusion band).

    ``visible_fn(origin_cam (3,), points_cam (N, 3)) -> bool (N,)``: True where the segment
    from the origin to the point is unobstructed (depth frame, mm).
    """
    z = check_depth(depth_mm, cam)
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
    z = check_depth(depth_mm, cam)
    n = check_image3(normals_cam, z.shape, "normals_cam")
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
    z = check_depth(depth_mm, cam)
    out = np.zeros(z.shape, bool)
    if light_pos_cam is None:
        return out
    spec = np.broadcast_to(np.asarray(specularity, np.float32), z.shape)
    n = check_image3(normals_cam, z.shape, "normals_cam")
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
    z = check_depth(depth_mm)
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
    z = check_depth(depth_mm)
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
    z = check_depth(depth_mm, cam)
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
