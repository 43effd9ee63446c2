"""Correspondence functions for the ICP loop, all ``corr(model, x) -> (q, n, ok)``.

``x`` (N, 3) are points already mapped into the model frame (mm); ``q`` (N, 3) is the
model point matched to each, ``n`` (N, 3) its unit normal and ``ok`` (N,) says whether
the match exists (inside the field, finite). Available:

- ``field_nearest`` / ``field_trilinear``: the precomputed closest-point field (fast path).
- ``vertex_nn``: exact nearest neighbour among the model's vertices (brute force, chunked
  over model points), the correctness oracle and the correspondence set Open3D's ICP uses.
- ``vertex_kdtree``: the same nearest vertex through a k-d tree on the host (scipy, a
  callback), for models of many vertices, such as a depth map's points, where brute force
  is slow; non-finite vertices (padding) are never matched. Not vmap-fast.
- ``mesh_exact_correspond(vertices, triangles)``: exact closest point on the triangles via a
  host callback to Open3D's RaycastingScene (for a final refinement; not vmap-fast).

A pair is further subject to ``normal_compatible`` where the points carry normals of their
own (``icp(..., normals=...)`` with ``ICPConfig.min_normal_cos``): a point matches only a
model point whose normal agrees with its own up to sign, so that surfaces at other
orientations (a wound's walls next to the bone) do not attract it.
"""

from __future__ import annotations

import functools
import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mreg.geometry.normals import triangle_normals
from mreg.registration.field import field_key, lookup_nearest, lookup_trilinear


class VertexModel(NamedTuple):
    """Model as a point set: vertices (M, 3) mm and unit normals (M, 3)."""

    vertices: jax.Array
    normals: jax.Array


def brute_force_nn(points, targets, chunk=2048):
    """Exact nearest target of every point: (indices (N,) int32, squared distances (N,)).

    Brute force in jnp, chunked over the targets (M, 3) so memory stays N x chunk.
    """
    points = jnp.asarray(points)
    targets = jnp.asarray(targets, points.dtype)
    m = targets.shape[0]
    n_chunks = -(-m // chunk)
    pad = n_chunks * chunk - m
    tp = jnp.concatenate([targets, jnp.full((pad, 3), jnp.inf, targets.dtype)]).reshape(n_chunks, chunk, 3)
    p2 = jnp.sum(points * points, -1)

    def body(carry, xs):
        best_d, best_i = carry
        t, k = xs
        # exact differences (not the |a|^2-2ab+|b|^2 expansion) keep float32 ties honest
        d = jnp.sum((points[:, None, :] - t[None, :, :]) ** 2, -1)
        d = jnp.where(jnp.isfinite(d), d, jnp.inf)
        j = jnp.argmin(d, 1).astype(jnp.int32)
        dj = jnp.take_along_axis(d, j[:, None], 1)[:, 0]
        better = dj < best_d
        return (jnp.where(better, dj, best_d), jnp.where(better, j + k * chunk, best_i)), None

    init = (jnp.full_like(p2, jnp.inf), jnp.zeros(points.shape[0], jnp.int32))
    (d, i), _ = jax.lax.scan(body, init, (tp, jnp.arange(n_chunks, dtype=jnp.int32)))
    return i.astype(jnp.int32), d


def normal_compatible(n_model, n_points, min_cos, axis=-1):
    """Whether each pair's unit normals agree up to sign: |n_model . n_points| >= min_cos (bool, the
    shape of the arrays without ``axis``); both normals in the same frame."""
    return jnp.abs(jnp.sum(n_model * n_points, axis)) >= min_cos


def field_nearest(field, x):
    """Nearest-voxel closest-point field lookup."""
    return lookup_nearest(field, x)


def field_trilinear(field, x):
    """Trilinear closest-point field lookup."""
    return lookup_trilinear(field, x)


def vertex_nn(model, x):
    """Exact nearest model vertex (and its normal) of each point."""
    i, _ = brute_force_nn(x, model.vertices)
    ok = jnp.all(jnp.isfinite(x), -1)
    return model.vertices[i].astype(x.dtype), model.normals[i].astype(x.dtype), ok


def _kdtree(vertices):
    """(k-d tree of the finite vertices, their indices), the last few trees kept by content."""
    from scipy.spatial import cKDTree

    key = (vertices.shape, hashlib.blake2b(np.ascontiguousarray(vertices).tobytes(), digest_size=16).digest())
    if key not in _TREES:
        keep = np.flatnonzero(np.all(np.isfinite(vertices), -1))
        if len(_TREES) >= 4:
            _TREES.pop(next(iter(_TREES)))
        _TREES[key] = (cKDTree(vertices[keep]), keep)
    return _TREES[key]


def _kdtree_host(vertices, normals, x):
    vertices, normals, x = np.asarray(vertices), np.asarray(normals), np.asarray(x)
    tree, keep = _kdtree(vertices)
    ok = np.all(np.isfinite(x), -1)
    _, j = tree.query(np.where(ok[:, None], x, 0.0), k=1)
    i = keep[j]
    return vertices[i].astype(x.dtype), normals[i].astype(x.dtype), ok


_TREES = {}


def vertex_kdtree(model, x):
    """Exact nearest model vertex (and its normal) of each point, by a k-d tree on the host."""
    shapes = (jax.ShapeDtypeStruct(x.shape, x.dtype), jax.ShapeDtypeStruct(x.shape, x.dtype),
              jax.ShapeDtypeStruct(x.shape[:-1], jnp.bool_))
    return jax.pure_callback(_kdtree_host, shapes, model.vertices, model.normals, x, vmap_method="sequential")


@functools.lru_cache(maxsize=8)
def _scene(key, vertices_bytes, triangles_bytes, nv, nf):
    import open3d as o3d

    v = np.frombuffer(vertices_bytes, np.float64).reshape(nv, 3)
    f = np.frombuffer(triangles_bytes, np.int64).reshape(nf, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(v.astype(np.float32), f.astype(np.uint32))
    return scene, triangle_normals(v, f)


def mesh_exact_correspond(vertices, triangles):
    """A correspondence function: exact closest point on the mesh (Open3D, host callback).

    Returns ``corr(model, x)``; ``model`` is ignored (pass None). Use as the ``correspond``
    argument of ``icp`` for a final refinement after the field has converged.
    """
    import open3d as o3d

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(triangles, np.int64)
    key = field_key(v, f, {})
    if key in _EXACT:  # the same callable for the same mesh, so jit does not retrace
        return _EXACT[key]
    scene, tn = _scene(key, v.tobytes(), f.tobytes(), len(v), len(f))

    def host(x):
        x = np.asarray(x)
        ok = np.all(np.isfinite(x), -1)
        ans = scene.compute_closest_points(o3d.core.Tensor(np.where(ok[:, None], x, 0).astype(np.float32)))
        q = ans["points"].numpy().astype(x.dtype)
        n = tn[ans["primitive_ids"].numpy()].astype(x.dtype)
        return q, n, ok

    def corr(model, x):
        shapes = (jax.ShapeDtypeStruct(x.shape, x.dtype), jax.ShapeDtypeStruct(x.shape, x.dtype),
                  jax.ShapeDtypeStruct(x.shape[:-1], jnp.bool_))
        return jax.pure_callback(host, shapes, x, vmap_method="sequential")

    _EXACT[key] = corr
    return corr


_EXACT = {}


CORRESPONDENCES = {"field_nearest": field_nearest, "field_trilinear": field_trilinear, "vertex_nn": vertex_nn,
                   "vertex_kdtree": vertex_kdtree}
