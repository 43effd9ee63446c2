"""A per-device correction of the D415's systematic depth error, learned from tracked captures.

A D415 unit reads depth with a smooth systematic error that averaging does not remove (wavy and
ring-shaped, of the order of 1 % of the distance; the paper names it its main limit). It is an
offset of the unit's disparity, so along a depth-imager ray it grows with the square of the depth.
The correction models the error of a point read at depth-imager coordinates ``p_d`` as

    e(p_d) = b(x_d, y_d) (z_d / z_ref)^2,    (x_d, y_d) = (X_d / Z_d, Y_d / Z_d)

with ``b`` a bilinear grid over the depth imager's normalised image coordinates. (A constant term,
for light scattered below the surface, would be nearly collinear with the grid's mean over the
range of working distances; what of it there is, the grid absorbs.) Point maps live in the colour
frame (depth aligned to colour with the extrinsics the device reports), so a point is taken to the
depth imager with the reported depth-from-colour extrinsics ``T_depth_colour``, moved along its
depth ray to the depth it should have read, and brought back to colour with the depth-to-colour
extrinsics ``T_colour_depth`` the correction found: a unit's reported extrinsics are off by a
fraction of a degree and a millimetre, which moves the whole point cloud rigidly.

``calibrate`` learns both from captures whose femur pose is known, alternating ``fit`` (the grid:
every femur pixel gives one sample, the depth it reads minus the depth of the femur model's surface
along its ray (``depth_samples``); least squares with a second-difference smoothness penalty and a
small pull towards zero where no sample falls) and ``fit_extrinsics`` (one rigid transform for all
captures, point-to-plane Gauss-Newton against the model placed at each capture's pose). ``apply`` is
pure JAX (jit / vmap). Which poses to trust for the training captures (the simulator's, the tracker
chain's, the registrations') is the caller's choice (``experiments/depth_correction.py`` compares
them).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mreg.geometry import se3_np


class DepthCorrectionError(ValueError):
    """Bad input to the depth correction (shapes, too few samples, an unreadable file)."""


class DepthCorrection(NamedTuple):
    """A learned correction (a pytree of arrays; see the module docstring).

    bias_mm: (Gy, Gx) float32 grid of b at ``z_ref_mm`` (mm; positive: the unit reads too deep);
    x_range / y_range: (2,) float32 normalised depth-imager coordinates of the grid's first and last
    nodes; z_ref_mm: () float32; T_depth_colour: (4, 4) float32 colour-frame points -> depth-imager
    points, as the device reports it (how the point map was aligned); T_colour_depth: (4, 4) float32
    depth-imager points -> colour-frame points, as the correction found it.
    """

    bias_mm: np.ndarray
    x_range: np.ndarray
    y_range: np.ndarray
    z_ref_mm: np.ndarray
    T_depth_colour: np.ndarray
    T_colour_depth: np.ndarray


def _depth_frame(xyz_colour, T_depth_colour, xp):
    R, t = T_depth_colour[:3, :3], T_depth_colour[:3, 3]
    return xyz_colour @ R.T + t


def bias_at(correction, p_depth, xp=jnp):
    """b(x_d, y_d) (mm at z_ref) along the rays of depth-imager points (..., 3) (bilinear in the grid,
    clamped at its border)."""
    c = correction
    z = p_depth[..., 2]
    zs = xp.where(z > 1e-6, z, 1.0)
    Gy, Gx = c.bias_mm.shape
    gx = (p_depth[..., 0] / zs - c.x_range[0]) / (c.x_range[1] - c.x_range[0]) * (Gx - 1)
    gy = (p_depth[..., 1] / zs - c.y_range[0]) / (c.y_range[1] - c.y_range[0]) * (Gy - 1)
    gx, gy = xp.clip(gx, 0.0, Gx - 1.0), xp.clip(gy, 0.0, Gy - 1.0)
    x0 = xp.clip(xp.floor(gx).astype(xp.int32), 0, Gx - 2)
    y0 = xp.clip(xp.floor(gy).astype(xp.int32), 0, Gy - 2)
    fx, fy = gx - x0, gy - y0
    b = xp.asarray(c.bias_mm)
    bias = ((1 - fy) * ((1 - fx) * b[y0, x0] + fx * b[y0, x0 + 1])
            + fy * ((1 - fx) * b[y0 + 1, x0] + fx * b[y0 + 1, x0 + 1]))
    return bias


def error_mm(correction, p_depth, xp=jnp):
    """e(p_d) (mm): the error the unit adds to the true depth-imager points p_d (..., 3)."""
    return bias_at(correction, p_depth, xp) * (p_depth[..., 2] / correction.z_ref_mm) ** 2


def apply(correction, xyz, valid):
    """Colour-frame point map (H, W, 3) (or points (N, 3)) with the correction removed; invalid
    points are returned unchanged. Pure JAX."""
    T = jnp.asarray(correction.T_depth_colour, jnp.float32)
    p = _depth_frame(jnp.asarray(xyz, jnp.float32), T, jnp)
    z = p[..., 2]
    # the true depth z_t of a reading z = z_t + a z_t^2 (a = b / z_ref^2): the quadratic's root near z
    a = bias_at(correction, p) / correction.z_ref_mm ** 2
    root = jnp.sqrt(jnp.maximum(1.0 + 4.0 * a * z, 1e-6))
    z_true = 2.0 * z / (1.0 + root)
    scale = jnp.where(valid & (z > 1e-6), z_true / jnp.where(z > 1e-6, z, 1.0), 1.0)
    p_corrected = p * scale[..., None]
    T_colour_depth = jnp.asarray(correction.T_colour_depth, jnp.float32)
    out = p_corrected @ T_colour_depth[:3, :3].T + T_colour_depth[:3, 3]
    return jnp.where(valid[..., None], out, xyz)


def _scene(mesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles, np.uint32)))
    return scene


def depth_samples(xyz, mask, T_cam_femur, mesh, T_depth_colour, max_abs_mm=10.0, min_cos=0.3, T_colour_depth=None,
                  scene=None):
    """Samples (N, 4) float64 ``(x_d, y_d, z_d, dz)`` of the depth error at the pixels of ``mask``:
    the ray's normalised depth-imager coordinates, the depth of the model's surface along it (mm)
    and the error read there (mm).

    ``xyz`` (H, W, 3) colour-frame point map (mm), ``mask`` (H, W) bool (the femur's pixels with
    valid depth), ``T_cam_femur`` the femur's pose in the colour frame, ``mesh`` an
    ``mreg.io``/``sim`` mesh (``vertices`` mm, ``triangles``) in femur coordinates (``scene``: its
    Open3D ray-casting scene, when the caller keeps one). The points go to the depth imager with
    ``T_depth_colour``, the femur with the inverse of ``T_colour_depth`` (default: the inverse of
    ``T_depth_colour``). ``dz`` is the
    depth read minus the depth of the mesh along the pixel's depth-imager ray; rays that miss, hit
    the surface at a grazing angle (|cos| < ``min_cos``) or disagree by more than ``max_abs_mm``
    (a pixel that is not the femur's) give no sample.
    """
    import open3d as o3d

    xyz, mask = np.asarray(xyz, np.float64), np.asarray(mask, bool)
    if xyz.shape[:2] != mask.shape or xyz.shape[-1] != 3:
        raise DepthCorrectionError(f"xyz {xyz.shape} and mask {mask.shape} do not match")
    p_depth = _depth_frame(xyz[mask], np.asarray(T_depth_colour, np.float64), np)
    p_depth = p_depth[p_depth[:, 2] > 1e-6]
    if len(p_depth) == 0:
        return np.zeros((0, 4))
    T_cd = se3_np.inverse(np.asarray(T_depth_colour, np.float64)) if T_colour_depth is None else T_colour_depth
    T_femur_depth = se3_np.inverse(se3_np.inverse(np.asarray(T_cd, np.float64)) @ np.asarray(T_cam_femur, np.float64))
    dirs_depth = p_depth / np.linalg.norm(p_depth, axis=1, keepdims=True)
    origin = T_femur_depth[:3, 3]
    dirs = dirs_depth @ T_femur_depth[:3, :3].T
    scene = _scene(mesh) if scene is None else scene
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    cos = np.abs(np.sum(normals * dirs, 1))
    z_true = t_hit * dirs_depth[:, 2]
    dz = p_depth[:, 2] - z_true
    keep = np.isfinite(t_hit) & (cos >= min_cos) & (np.abs(dz) <= max_abs_mm)
    p = p_depth[keep]
    return np.stack([p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], z_true[keep], dz[keep]], 1)


def fit(samples, T_depth_colour, grid_shape=(36, 64), x_range=(-0.66, 0.66), y_range=(-0.38, 0.38),
        z_ref_mm=500.0, smoothness=30.0, prior=1e-3, T_colour_depth=None):
    """The least-squares correction of ``samples`` (N, 4) from ``depth_samples`` (see the module
    docstring): minimises sum (b(x, y) (z / z_ref)^2 - dz)^2 + smoothness * N / G * |D2 b|^2 +
    prior * N / G * |b|^2 over the grid b (``grid_shape`` (Gy, Gx) nodes spanning ``x_range`` x
    ``y_range``), with D2 the grid's second differences along rows and columns. The correction
    keeps ``T_colour_depth`` (default: the inverse of ``T_depth_colour``)."""
    s = np.asarray(samples, np.float64)
    if s.ndim != 2 or s.shape[1] != 4:
        raise DepthCorrectionError(f"samples must be (N, 4) (x_d, y_d, z_d, dz), got {s.shape}")
    Gy, Gx = (int(g) for g in grid_shape)
    G = Gy * Gx
    if len(s) < 10 * 4:
        raise DepthCorrectionError(f"{len(s)} samples: too few to fit a depth correction")
    gx = np.clip((s[:, 0] - x_range[0]) / (x_range[1] - x_range[0]) * (Gx - 1), 0, Gx - 1)
    gy = np.clip((s[:, 1] - y_range[0]) / (y_range[1] - y_range[0]) * (Gy - 1), 0, Gy - 1)
    x0 = np.clip(np.floor(gx).astype(int), 0, Gx - 2)
    y0 = np.clip(np.floor(gy).astype(int), 0, Gy - 2)
    fx, fy = gx - x0, gy - y0
    scale = (s[:, 2] / z_ref_mm) ** 2
    idx = np.stack([y0 * Gx + x0, y0 * Gx + x0 + 1, (y0 + 1) * Gx + x0, (y0 + 1) * Gx + x0 + 1], 1)
    wts = np.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], 1) * scale[:, None]
    A = np.zeros((G, G))  # the normal equations
    rhs = np.zeros(G)
    for i in range(4):
        np.add.at(rhs, idx[:, i], wts[:, i] * s[:, 3])
        for j in range(4):
            np.add.at(A, (idx[:, i], idx[:, j]), wts[:, i] * wts[:, j])
    lam = float(len(s)) / G
    D = _second_differences(Gy, Gx)
    A += smoothness * lam * (D.T @ D) + prior * lam * np.eye(G)
    bias = np.linalg.solve(A, rhs)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    T_cd = se3_np.inverse(np.asarray(T_depth_colour, np.float64)) if T_colour_depth is None else T_colour_depth
    return DepthCorrection(bias_mm=f32(bias.reshape(Gy, Gx)), x_range=f32(x_range), y_range=f32(y_range),
                           z_ref_mm=f32(z_ref_mm), T_depth_colour=f32(T_depth_colour), T_colour_depth=f32(T_cd))


def _second_differences(Gy, Gx):
    """Dense (M, Gy*Gx) matrix of the grid's second differences along columns and rows."""
    rows = []
    for y in range(Gy):
        for x in range(1, Gx - 1):
            r = np.zeros(Gy * Gx)
            r[y * Gx + x - 1], r[y * Gx + x], r[y * Gx + x + 1] = 1.0, -2.0, 1.0
            rows.append(r)
    for y in range(1, Gy - 1):
        for x in range(Gx):
            r = np.zeros(Gy * Gx)
            r[(y - 1) * Gx + x], r[y * Gx + x], r[(y + 1) * Gx + x] = 1.0, -2.0, 1.0
            rows.append(r)
    return np.array(rows)


def save(correction, path):
    """Write a correction to ``path`` (.npz)."""
    np.savez(Path(path), **{k: np.asarray(v) for k, v in correction._asdict().items()})


def load(path):
    """Read a correction written by ``save``; a clear error for a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise DepthCorrectionError(f"depth correction {path} not found")
    try:
        with np.load(path) as z:
            fields = {k: np.asarray(z[k], np.float32) for k in DepthCorrection._fields}
    except (KeyError, ValueError, OSError) as e:
        raise DepthCorrectionError(f"{path} is not a depth correction written by mreg ({e})") from None
    return DepthCorrection(**fields)


def fit_extrinsics(points_depth, poses, mesh, T_colour_depth, iterations=8, huber_mm=1.0, max_dist_mm=8.0,
                   max_points=3000, scene=None):
    """The depth-to-colour extrinsics (4, 4) that put the captures' depth-imager points onto the femur.

    ``points_depth``: per capture, its femur points (N_i, 3) in the depth imager's frame (corrected for
    the bias); ``poses``: per capture, T_cam_femur in the colour frame; ``T_colour_depth``: the start.
    Gauss-Newton on one rigid transform, left-multiplied (``T <- exp(xi) T``, xi = (v mm, w rad) as in
    ``mreg.geometry.se3_np``), point-to-plane against the model's closest points (Open3D), Huber
    weights at ``huber_mm``, pairs beyond ``max_dist_mm`` left out.
    """
    import open3d as o3d

    scene = _scene(mesh) if scene is None else scene
    T = np.asarray(T_colour_depth, np.float64)
    rng = np.random.default_rng(0)
    subsets = [q if len(q) <= max_points else q[rng.choice(len(q), max_points, replace=False)]
               for q in (np.asarray(q, np.float64) for q in points_depth)]
    for _ in range(int(iterations)):
        H, g = np.zeros((6, 6)), np.zeros(6)
        for q, T_cam_femur in zip(subsets, poses):
            if len(q) == 0:
                continue
            p = se3_np.transform_points(T, q)  # colour frame
            T_femur_cam = se3_np.inverse(np.asarray(T_cam_femur, np.float64))
            hit = scene.compute_closest_points(o3d.core.Tensor(se3_np.transform_points(T_femur_cam, p).astype(np.float32)))
            c = se3_np.transform_points(np.asarray(T_cam_femur, np.float64), hit["points"].numpy().astype(np.float64))
            n = hit["primitive_normals"].numpy().astype(np.float64) @ np.asarray(T_cam_femur, np.float64)[:3, :3].T
            r = np.sum(n * (p - c), 1)
            keep = np.linalg.norm(p - c, axis=1) <= max_dist_mm
            w = np.where(np.abs(r) <= huber_mm, 1.0, huber_mm / np.maximum(np.abs(r), 1e-9)) * keep
            J = np.concatenate([n, np.cross(p, n)], 1)
            H += (J * w[:, None]).T @ J
            g += (J * w[:, None]).T @ r
        if not np.any(H):
            raise DepthCorrectionError("no capture has femur points near the model: cannot fit the extrinsics")
        xi = -np.linalg.solve(H + 1e-6 * np.diag(np.diag(H)), g)
        T = se3_np.exp(xi) @ T
    return T


def calibrate(captures, poses, mesh, T_depth_colour, rounds=3, max_abs_mm=10.0, extrinsics=True, **fit_kw):
    """A device's DepthCorrection from its captures with known femur poses (see the module docstring).

    ``captures``: [(xyz (H, W, 3) colour-frame point map, mask (H, W) bool femur pixels)]; ``poses``:
    their T_cam_femur; ``T_depth_colour``: the device's reported extrinsics. With ``extrinsics`` the
    extrinsics are fitted first (the rigid part of the error), then ``rounds`` times the grid and the
    extrinsics in turn; without, the grid alone. ``fit_kw`` go to ``fit``.
    """
    scene = _scene(mesh)
    T_dc = np.asarray(T_depth_colour, np.float64)
    T_cd = se3_np.inverse(T_dc)
    read = [se3_np.transform_points(T_dc, np.asarray(xyz, np.float64)[mask]) for xyz, mask in captures]  # depth frame
    if extrinsics:
        T_cd = fit_extrinsics(read, poses, mesh, T_cd, scene=scene)
    correction = None
    for _ in range(max(int(rounds), 1) if extrinsics else 1):
        samples = np.concatenate([depth_samples(xyz, mask, T, mesh, T_dc, max_abs_mm=max_abs_mm, T_colour_depth=T_cd,
                                                scene=scene) for (xyz, mask), T in zip(captures, poses)], 0)
        correction = fit(samples, T_dc, T_colour_depth=T_cd, **fit_kw)
        if extrinsics:
            in_depth = correction._replace(T_colour_depth=np.eye(4, dtype=np.float32))  # corrected, left in the depth frame
            points = [np.asarray(apply(in_depth, np.asarray(xyz, np.float32)[mask], np.ones(int(mask.sum()), bool)),
                                 np.float64) for xyz, mask in captures]
            T_cd = fit_extrinsics(points, poses, mesh, T_cd, scene=scene)
            correction = correction._replace(T_colour_depth=T_cd.astype(np.float32))
    return correction
