"""Surface normals: of triangle meshes (from the winding), of point clouds (local PCA), of point maps.

Mesh normals are outward for a mesh wound counter-clockwise seen from outside (right-hand
rule). A point cloud has no winding, so its normals are oriented by a rule the caller names:
away from the cloud's centroid, or towards a viewpoint. A point map (H, W, 3) is an image of
points; its normals come from central differences and face the camera.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def _cross_products(vertices, triangles):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles)
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 x area x normal


def triangle_normals(vertices, triangles):
    """Unit normals (F, 3) float64 of triangles (a degenerate triangle gives zero)."""
    n = _cross_products(vertices, triangles)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def triangle_areas(vertices, triangles):
    """Areas (F,) float64 of triangles, mm^2."""
    return 0.5 * np.linalg.norm(_cross_products(vertices, triangles), axis=1)


def vertex_normals(vertices, triangles):
    """Unit area-weighted vertex normals (V, 3) float64 (zero for a vertex no triangle uses)."""
    cr = _cross_products(vertices, triangles)
    f = np.asarray(triangles)
    n = np.zeros((len(vertices), 3))
    for k in range(3):
        np.add.at(n, f[:, k], cr)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def point_cloud_normals(points, k=12):
    """Unit normals (N, 3) of a point cloud by PCA of each point's k nearest neighbours,
    oriented away from the cloud's centroid (outward for a convex-ish patch of a bone)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    k = min(k, len(P))
    _, idx = cKDTree(P).query(P, k)
    nb = P[idx] - P[idx].mean(1, keepdims=True)
    _, _, vt = np.linalg.svd(np.einsum("nki,nkj->nij", nb, nb))
    n = vt[:, 2]
    flip = np.sum(n * (P - P.mean(0)), 1) < 0
    return np.where(flip[:, None], -n, n)


def point_cloud_normals_towards(points, viewpoint=np.zeros(3), radius_mm=4.0, max_nn=30):
    """Unit normals (N, 3) of a point cloud by PCA of the neighbours within radius_mm (at most
    max_nn; Open3D), each oriented towards viewpoint (3,), e.g. the camera centre."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_mm, max_nn=max_nn))
    pc.orient_normals_towards_camera_location(np.asarray(viewpoint, np.float64))
    return np.asarray(pc.normals)


def point_map_normals(xyz, valid):
    """Normals (H, W, 3) of a point map from central differences, oriented to the camera.

    ``xyz`` (H, W, 3) mm, ``valid`` (H, W) bool. Returns (normals, ok) where ``ok``
    marks pixels whose four neighbours are valid. Works on NumPy or JAX arrays.
    """
    xp = jnp if isinstance(xyz, jnp.ndarray) and not isinstance(xyz, np.ndarray) else np
    pad = lambda a: xp.pad(a, [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2))
    P, V = pad(xyz), pad(valid)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    ok = valid & V[1:-1, 2:] & V[1:-1, :-2] & V[2:, 1:-1] & V[:-2, 1:-1]
    n = xp.cross(dx, dy)
    norm = xp.linalg.norm(n, axis=-1, keepdims=True)
    n = n / xp.where(norm > 0, norm, 1.0)
    # Orient towards the camera (n . p < 0).
    flip = xp.sum(n * xyz, -1, keepdims=True) > 0
    n = xp.where(flip, -n, n)
    return xp.where(ok[..., None], n, 0.0), ok
