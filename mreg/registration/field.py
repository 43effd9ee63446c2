"""Closest-point field: the model's closest surface point and normal on a voxel grid.

The pre-operative model is fixed, so instead of a k-d tree in the ICP loop we
precompute, for every voxel centre of a grid around the bone (by default the
distal part of the femur plus a margin), the closest point on the mesh and the
normal of the triangle it lies on. Inside the jitted loop a correspondence is a
gather from one packed ``(n_voxels, 6)`` float32 table (nearest voxel), or a
blend of the 8 surrounding voxels (trilinear).

Grid: voxel ``(i, j, k)`` has its centre at ``origin + (i, j, k) * voxel_mm``
(model frame, mm). In memory the table is stored in bricks of ``BRICK``^3 voxels
(the grid padded to whole bricks), so that the voxels a view of the bone touches
lie on few memory pages: that makes the lookups about 25 % faster than a
row-major table. On disk (and through ``rowmajor_table``) the table is row-major,
flat index ``(i * ny + j) * nz + k``. Fields are cached to disk as npz keyed by a
hash of the mesh and the grid parameters (format in data_specs/registration.md).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mreg.geometry.normals import triangle_normals

FIELD_FORMAT_VERSION = 1
BRICK = 4  # in-memory brick edge (voxels); a power of two
_BRICK_BITS = BRICK.bit_length() - 1


class FieldError(ValueError):
    """A closest-point field that cannot be built or read."""


class ClosestPointField(NamedTuple):
    """A closest-point field (a pytree: pass it to jitted functions as an argument).

    table: (n_rows, 6) float32, closest point (mm, model frame) then unit normal, in the
        bricked layout (see the module docstring; ``rowmajor_table`` gives the plain grid).
    origin: (3,) float32, centre of voxel (0, 0, 0) in mm.
    voxel_mm: () float32, voxel edge length.
    shape: (3,) int32, (nx, ny, nz).
    """

    table: jax.Array
    origin: jax.Array
    voxel_mm: jax.Array
    shape: jax.Array


def default_cache_dir():
    """$MREG_CACHE_DIR, else ~/.cache/mreg."""
    return Path(os.environ.get("MREG_CACHE_DIR") or Path.home() / ".cache" / "mreg")


def distal_axis(axis):
    """A unit (3,) float64 direction from ``axis``: a 3-vector (pointing proximally), or a file axis index."""
    a = np.eye(3)[int(axis)] if np.ndim(axis) == 0 else np.asarray(axis, np.float64).reshape(3)
    n = np.linalg.norm(a)
    if not np.isfinite(n) or n < 1e-9:
        raise FieldError(f"axis must be a finite non-zero 3-vector or 0/1/2, got {axis!r}")
    return a / n


def region_bounds(vertices, region="distal", length_mm=120.0, margin_mm=15.0, axis=(0.0, 0.0, 1.0)):
    """Axis-aligned box (lo, hi) in mm (model frame) around the part of the mesh the field covers.

    region: "distal" keeps vertices within ``length_mm`` of the lowest vertex along ``axis`` (a
    direction pointing proximally, e.g. the femur's mechanical axis ``FemurFrame.mechanical_axis``;
    a file axis index is accepted too), so the distal end is the minimum; "full" keeps all. The
    box is grown by ``margin_mm`` on every side.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if region == "distal":
        h = v @ distal_axis(axis)
        v = v[h <= h.min() + length_mm]
    elif region != "full":
        raise FieldError(f"region must be 'distal' or 'full', got {region!r}")
    return v.min(0) - margin_mm, v.max(0) + margin_mm


def mesh_closest_points(vertices, triangles, query, chunk=500_000):
    """Exact closest points on the mesh and their triangle normals (Open3D RaycastingScene).

    query (M, 3) mm -> (points (M, 3) float64, normals (M, 3) float64, triangle ids (M,)).
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(vertices, np.float32), np.asarray(triangles, np.uint32))
    tn = triangle_normals(vertices, triangles)
    q = np.asarray(query, np.float32)
    pts = np.empty((len(q), 3), np.float64)
    ids = np.empty(len(q), np.int64)
    for s in range(0, len(q), chunk):
        ans = scene.compute_closest_points(o3d.core.Tensor(q[s:s + chunk]))
        pts[s:s + chunk] = ans["points"].numpy()
        ids[s:s + chunk] = ans["primitive_ids"].numpy()
    return pts, tn[ids], ids


def field_key(vertices, triangles, params):
    """Hex key of a field: sha1 of the mesh arrays and the grid parameters."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(triangles, np.int64).tobytes())
    h.update(json.dumps({**params, "version": FIELD_FORMAT_VERSION}, sort_keys=True).encode())
    return h.hexdigest()[:20]


def build_field(vertices, triangles, voxel_mm=1.0, region="distal", length_mm=120.0, margin_mm=15.0,
                axis=(0.0, 0.0, 1.0)):
    """Build a ClosestPointField for a mesh (vertices mm, triangles) over a region box (``region_bounds``)."""
    if voxel_mm <= 0:
        raise FieldError(f"voxel_mm must be positive, got {voxel_mm}")
    lo, hi = region_bounds(vertices, region, length_mm, margin_mm, axis)
    shape = np.ceil((hi - lo) / voxel_mm).astype(np.int64) + 1
    if np.prod(shape) > 60_000_000:
        raise FieldError(f"field of {tuple(shape)} voxels is too large; raise voxel_mm or shrink the region")
    axes = [lo[d] + voxel_mm * np.arange(shape[d]) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pts, nrm, _ = mesh_closest_points(vertices, triangles, grid)
    table = np.concatenate([pts, nrm], 1).astype(np.float32)
    return make_field(table, lo, voxel_mm, shape)


def _padded(shape):
    return [-(-int(n) // BRICK) * BRICK for n in shape]


def make_field(table, origin, voxel_mm, shape):
    """Wrap a row-major (nx*ny*nz, 6) NumPy table and the grid as a ClosestPointField (bricked)."""
    nx, ny, nz = (int(n) for n in shape)
    px, py, pz = _padded(shape)
    b = BRICK
    grid = np.zeros((px, py, pz, 6), np.float32)
    grid[:nx, :ny, :nz] = np.asarray(table, np.float32).reshape(nx, ny, nz, 6)
    bricked = grid.reshape(px // b, b, py // b, b, pz // b, b, 6).transpose(0, 2, 4, 1, 3, 5, 6).reshape(-1, 6)
    return ClosestPointField(
        table=jnp.asarray(bricked),
        origin=jnp.asarray(origin, jnp.float32),
        voxel_mm=jnp.asarray(voxel_mm, jnp.float32),
        shape=jnp.asarray(shape, jnp.int32),
    )


def rowmajor_table(field):
    """The field's table as a row-major (nx*ny*nz, 6) NumPy array (flat index (i*ny + j)*nz + k)."""
    nx, ny, nz = (int(n) for n in np.asarray(field.shape))
    px, py, pz = _padded((nx, ny, nz))
    b = BRICK
    t = np.asarray(field.table).reshape(px // b, py // b, pz // b, b, b, b, 6).transpose(0, 3, 1, 4, 2, 5, 6)
    return t.reshape(px, py, pz, 6)[:nx, :ny, :nz].reshape(-1, 6)


def save_field(path, field, key="", params=None):
    """Write a field to ``path`` (npz; see data_specs/registration.md)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")  # per process: workers may build the same field
    np.savez(tmp, table=rowmajor_table(field), origin=np.asarray(field.origin, np.float64),
             voxel_mm=np.float64(field.voxel_mm), shape=np.asarray(field.shape, np.int64),
             key=np.str_(key), params=np.str_(json.dumps(params or {}, sort_keys=True)),
             version=np.int64(FIELD_FORMAT_VERSION))
    os.replace(tmp, path)
    return path


def load_field(path, expect_key=None):
    """Read a field written by save_field; refuses a wrong version, key or table size."""
    path = Path(path)
    try:
        z = np.load(path)
        version = int(z["version"])
        table, origin, voxel, shape, key = z["table"], z["origin"], float(z["voxel_mm"]), z["shape"], str(z["key"])
    except (OSError, KeyError, ValueError) as e:
        raise FieldError(f"cannot read closest-point field {path}: {e}") from e
    if version != FIELD_FORMAT_VERSION:
        raise FieldError(f"{path}: field format version {version}, expected {FIELD_FORMAT_VERSION}")
    if expect_key is not None and key != expect_key:
        raise FieldError(f"{path}: field key {key} does not match the mesh/grid ({expect_key})")
    if table.shape != (int(np.prod(shape)), 6):
        raise FieldError(f"{path}: table shape {table.shape} does not match grid {tuple(shape)}")
    return make_field(table, origin, voxel, shape)


def cached_field(mesh, voxel_mm=1.0, region="distal", length_mm=120.0, margin_mm=15.0, cache_dir=None,
                 axis=(0.0, 0.0, 1.0)):
    """Load the field for (mesh, grid params) from the cache, building and saving it if absent.

    ``mesh`` has ``.vertices`` (mm) and ``.triangles``; ``axis``: the distal cut's direction (see
    region_bounds), part of the key. Returns (field, path).
    """
    params = dict(voxel_mm=float(voxel_mm), region=region, length_mm=float(length_mm), margin_mm=float(margin_mm),
                  axis=[round(float(a), 12) for a in distal_axis(axis)])
    key = field_key(mesh.vertices, mesh.triangles, params)
    path = Path(cache_dir or default_cache_dir()) / f"cpfield_{key}.npz"
    if path.is_file():
        try:
            return load_field(path, expect_key=key), path
        except FieldError:
            pass  # corrupt or stale: rebuild below
    field = build_field(mesh.vertices, mesh.triangles, **params)
    save_field(path, field, key, params)
    return field, path


# ---------------------------------------------------------------- lookups (jit-able)

def _flat_index(field, i, j, k):
    """Row of voxel (i, j, k) (int32 arrays, inside the grid) in the bricked table."""
    nb = (field.shape + (BRICK - 1)) >> _BRICK_BITS  # bricks per axis
    brick = ((i >> _BRICK_BITS) * nb[1] + (j >> _BRICK_BITS)) * nb[2] + (k >> _BRICK_BITS)
    m = BRICK - 1
    return (brick << (3 * _BRICK_BITS)) | ((((i & m) << _BRICK_BITS) | (j & m)) << _BRICK_BITS) | (k & m)


def lookup_nearest(field, points):
    """Nearest-voxel lookup. points (..., 3) mm, model frame.

    Returns (closest (..., 3), normal (..., 3), inside (...,) bool); points outside
    the grid (or NaN) get inside=False and a clamped, meaningless lookup.
    """
    g = (points - field.origin) / field.voxel_mm
    ijk = jnp.round(g).astype(jnp.int32)
    inside = jnp.all((ijk >= 0) & (ijk < field.shape), -1) & jnp.all(jnp.isfinite(points), -1)
    ijk = jnp.clip(ijk, 0, field.shape - 1)
    row = jnp.take(field.table, _flat_index(field, ijk[..., 0], ijk[..., 1], ijk[..., 2]), axis=0, mode="clip")
    return row[..., :3], row[..., 3:], inside


def lookup_nearest_soa(field, xT):
    """lookup_nearest in structure-of-arrays layout: xT (3, N) -> (qT (3, N), nT (3, N), inside (N,))."""
    g = (xT - field.origin[:, None]) / field.voxel_mm
    ijk = jnp.round(g).astype(jnp.int32)
    s = field.shape[:, None]
    inside = jnp.all((ijk >= 0) & (ijk < s), 0) & jnp.all(jnp.isfinite(xT), 0)
    ijk = jnp.clip(ijk, 0, s - 1)
    rows = jnp.take(field.table, _flat_index(field, ijk[0], ijk[1], ijk[2]), axis=0, mode="clip").T
    return rows[:3], rows[3:], inside


def lookup_trilinear(field, points):
    """Trilinear blend of the 8 surrounding voxels' closest points and normals (normal renormalised).

    Same signature as lookup_nearest; a point is inside when its whole cell is.
    """
    g = (points - field.origin) / field.voxel_mm
    base = jnp.floor(g)
    f = g - base
    b = base.astype(jnp.int32)
    inside = jnp.all((b >= 0) & (b < field.shape - 1), -1) & jnp.all(jnp.isfinite(points), -1)
    b = jnp.clip(b, 0, field.shape - 2)
    acc = jnp.zeros(points.shape[:-1] + (6,), jnp.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                off = jnp.array([dx, dy, dz], jnp.int32)
                w = (jnp.where(dx, f[..., 0], 1 - f[..., 0]) * jnp.where(dy, f[..., 1], 1 - f[..., 1])
                     * jnp.where(dz, f[..., 2], 1 - f[..., 2]))
                c = b + off
                row = jnp.take(field.table, _flat_index(field, c[..., 0], c[..., 1], c[..., 2]), axis=0, mode="clip")
                acc = acc + w[..., None] * row
    n = acc[..., 3:]
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return acc[..., :3], n, inside
