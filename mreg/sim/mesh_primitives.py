"""Procedural triangle meshes for the scene and its props: grids, tubes, boxes, spheres, cylinders, swept
sections, splines, smooth noise and ray hits; every mesh in mm with ``source="parametric"``."""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.se3_np import unit
from mreg.io.mesh import Mesh


def make_mesh(vertices, triangles, name):
    """A parametric Mesh: vertices (V, 3) float64 mm, triangles (F, 3) int32."""
    return Mesh(vertices=np.asarray(vertices, np.float64), triangles=np.asarray(triangles, np.int32), name=name, source="parametric")


def grid_triangles(n_rows, n_cols, wrap_cols=False, wrap_rows=False):
    """Triangles of a (n_rows, n_cols) vertex grid (row-major vertex ids)."""
    r = np.arange(n_rows if wrap_rows else n_rows - 1)
    c = np.arange(n_cols if wrap_cols else n_cols - 1)
    rr, cc = np.meshgrid(r, c, indexing="ij")
    r1, c1 = (rr + 1) % n_rows, (cc + 1) % n_cols
    a, b, d, e = rr * n_cols + cc, rr * n_cols + c1, r1 * n_cols + cc, r1 * n_cols + c1
    return np.concatenate([np.stack([a, d, b], -1).reshape(-1, 3), np.stack([b, d, e], -1).reshape(-1, 3)])


def concat_meshes(meshes, name):
    """One Mesh of the meshes' vertices and triangles, in order."""
    vs, fs, off = [], [], 0
    for m in meshes:
        vs.append(m.vertices)
        fs.append(m.triangles + off)
        off += len(m.vertices)
    return make_mesh(np.concatenate(vs), np.concatenate(fs), name)


def from_open3d(m, name):
    """A parametric Mesh from an open3d TriangleMesh."""
    return make_mesh(np.asarray(m.vertices), np.asarray(m.triangles), name)


def frame_z_to(direction):
    """Rotation (3, 3) whose third column is ``direction``."""
    z = unit(direction)
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = unit(x)
    return np.stack([x, np.cross(z, x), z], 1)


def cylinder(p0, p1, radius, resolution=24, name="cylinder"):
    import open3d as o3d

    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    h = float(np.linalg.norm(p1 - p0))
    m = from_open3d(o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=h, resolution=resolution, split=2), name)
    T = np.eye(4)
    T[:3, :3] = frame_z_to(p1 - p0)
    T[:3, 3] = (p0 + p1) / 2
    return m.transformed(T)


def sphere(centre, radius, resolution=20, name="sphere"):
    import open3d as o3d

    m = from_open3d(o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution), name)
    return dataclasses.replace(m, vertices=m.vertices + np.asarray(centre, float))


def box(centre, axes, half_extents, name="box"):
    """Box with centre, rotation ``axes`` (3, 3) columns and half extents (3,)."""
    import open3d as o3d

    h = np.asarray(half_extents, float)
    m = from_open3d(o3d.geometry.TriangleMesh.create_box(*(2 * h)), name)
    v = (m.vertices - h) @ np.asarray(axes).T + np.asarray(centre, float)
    return dataclasses.replace(m, vertices=v)


def smooth_noise(rng, shape, sigma, wrap_axes=()):
    """Zero-mean, unit-std Gaussian-smoothed random field of ``shape``; ``sigma`` in samples per axis."""
    from scipy.ndimage import gaussian_filter

    f = rng.standard_normal(shape)
    mode = ["wrap" if a in wrap_axes else "reflect" for a in range(len(shape))]
    f = gaussian_filter(f, sigma, mode=mode)
    return (f - f.mean()) / (f.std() + 1e-12)


def ray_hits(scene, origins, directions):
    """(t_hit, geometry_ids), each of the rays' shape (...,): first hits of rays (..., 3) in an Open3D RaycastingScene."""
    import open3d as o3d

    rays = np.concatenate([origins, directions], -1).astype(np.float32).reshape(-1, 6)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    return out["t_hit"].numpy().reshape(origins.shape[:-1]), out["geometry_ids"].numpy().reshape(origins.shape[:-1])


def sweep_rect(path, width_dir, widths, thicks, name):
    """Closed box-section tube along ``path`` (P, 3); width along ``width_dir`` (P, 3)."""
    path = np.asarray(path, float)
    tang = np.gradient(path, axis=0)
    tang = unit(tang)
    w = width_dir - np.sum(width_dir * tang, -1, keepdims=True) * tang
    w = unit(w)
    h = np.cross(tang, w)
    corners = []
    for sw, sh in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        corners.append(path + sw * (widths / 2)[:, None] * w + sh * (thicks / 2)[:, None] * h)
    V = np.stack(corners, 1)  # (P, 4, 3)
    P = len(path)
    tri = grid_triangles(P, 4, wrap_cols=True)
    caps = np.array([[0, 2, 1], [0, 3, 2]])
    tri = np.concatenate([tri, caps, (caps[:, ::-1] + (P - 1) * 4)])
    return make_mesh(V.reshape(-1, 3), tri, name)


def polyline_spline(ctrl, n=40):
    """n points (n, 3) along the natural cubic spline through the control points (K, 3), by arc length."""
    from scipy.interpolate import CubicSpline

    ctrl = np.asarray(ctrl, float)
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))])
    cs = CubicSpline(d, ctrl, bc_type="natural")
    return cs(np.linspace(0, d[-1], n))
