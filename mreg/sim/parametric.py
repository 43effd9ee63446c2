"""Parametric bones: signed-distance models of femur, tibia, fibula and patella, meshed by marching tetrahedra.

The stand-ins when the shared anatomy meshes are absent; sizes in mm, right bones in the file
frame of the shared meshes (x anterior, y medial, z superior).
"""

from __future__ import annotations

import functools

import numpy as np

from mreg.io.mesh import Mesh, MeshError, read_only
from mreg.sim.femur_frame import AnatomyError


def _sd_sphere(p, c, r):
    return np.linalg.norm(p - np.asarray(c, float), axis=-1) - r


def _sd_capsule(p, a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1) - r


def _sd_ellipsoid(p, c, radii):
    """Approximate signed distance to an axis-aligned ellipsoid (exact on the surface's zero set)."""
    q = (p - np.asarray(c, float)) / np.asarray(radii, float)
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / np.asarray(radii, float), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _smin(a, b, k):
    """Smooth union of two signed distances (blend width k mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _ssub(a, b, k):
    """Smooth subtraction: a minus b."""
    return -_smin(-a, b, k)


# Kuhn triangulation of the unit cube into 6 tetrahedra sharing the 000-111 diagonal; it is
# conforming across neighbouring cubes, so the extracted surface is closed.
_CUBE = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _kuhn_tets():
    import itertools

    tets = []
    for perm in itertools.permutations(range(3)):
        c = np.zeros(3, int)
        path = [c.copy()]
        for ax in perm:
            c[ax] = 1
            path.append(c.copy())
        tets.append([int(np.flatnonzero((_CUBE == q).all(1))[0]) for q in path])
    return np.array(tets)


def marching_tetrahedra(field, origin, step):
    """Closed, outward-wound triangle surface of {field < 0} on a regular grid.

    field: (nx, ny, nz) values at grid points origin + step * (i, j, k); negative inside and
    positive on the whole grid boundary. Returns (vertices (V, 3) float64, triangles (F, 3) int32).
    """
    f = np.asarray(field, dtype=np.float64).copy()
    f[f == 0] = 1e-9
    nx, ny, nz = f.shape
    if (f[[0, -1]] < 0).any() or (f[:, [0, -1]] < 0).any() or (f[:, :, [0, -1]] < 0).any():
        raise MeshError("the shape touches the grid boundary: enlarge the grid")
    idx = np.arange(f.size).reshape(f.shape)
    corner = np.stack([idx[i:nx - 1 + i, j:ny - 1 + j, k:nz - 1 + k].ravel() for i, j, k in _CUBE], 1)
    flat = f.ravel()
    # keep only cubes that the surface crosses
    cf = flat[corner]
    crossing = (cf.min(1) < 0) & (cf.max(1) > 0)
    corner = corner[crossing]
    grid_pts = lambda ids: origin + step * np.stack(np.unravel_index(ids, f.shape), -1).astype(np.float64)
    edge_keys, tri_pairs, refs = [], [], []
    for tet in _kuhn_tets():
        t = corner[:, tet]  # (N, 4) grid ids
        val = flat[t]
        inside = val < 0
        code = inside @ (1 << np.arange(4))
        for c in range(1, 15):
            sel = code == c
            if not sel.any():
                continue
            tin = [i for i in range(4) if c >> i & 1]
            tout = [i for i in range(4) if not c >> i & 1]
            ts = t[sel]
            if len(tin) in (1, 3):
                a = tin[0] if len(tin) == 1 else tout[0]
                others = [i for i in range(4) if i != a]
                tris = [[(a, others[0]), (a, others[1]), (a, others[2])]]
            else:
                (a, b), (cc, d) = tin, tout
                tris = [[(a, cc), (a, d), (b, d)], [(a, cc), (b, d), (b, cc)]]
            ref = grid_pts(ts[:, tout]).mean(1) - grid_pts(ts[:, tin]).mean(1)
            for tri in tris:
                keys = []
                for i, j in tri:
                    lo = np.minimum(ts[:, i], ts[:, j]).astype(np.int64)
                    hi = np.maximum(ts[:, i], ts[:, j]).astype(np.int64)
                    keys.append(lo * f.size + hi)
                edge_keys.append(np.stack(keys, 1))
                refs.append(ref)
    keys = np.concatenate(edge_keys)
    ref = np.concatenate(refs)
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    lo, hi = uniq // f.size, uniq % f.size
    fl, fh = flat[lo], flat[hi]
    w = np.clip(fl / (fl - fh), 0.02, 0.98)[:, None]
    verts = grid_pts(lo) * (1 - w) + grid_pts(hi) * w
    tris = inv.reshape(-1, 3).astype(np.int32)
    n = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    flip = np.einsum("ij,ij->i", n, ref) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return verts, tris


def _mesh_sdf(sdf, lo, hi, grid_mm, name):
    lo = np.asarray(lo, float) - 2 * grid_mm
    hi = np.asarray(hi, float) + 2 * grid_mm
    axes = [np.arange(a, b + grid_mm, grid_mm) for a, b in zip(lo, hi)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    field = sdf(P.reshape(-1, 3)).reshape(P.shape[:3])
    v, f = marching_tetrahedra(field, lo, grid_mm)
    return Mesh(vertices=v, triangles=f, name=name, source="parametric", scale_to_mm=1.0)


def _check_grid(grid_mm):
    if not 0.5 <= grid_mm <= 6.0:
        raise AnatomyError(f"grid_mm must be within 0.5-6 mm, got {grid_mm}")


def parametric_femur(length_mm=430.0, head_radius_mm=23.0, epicondylar_width_mm=80.0,
                     neck_shaft_angle_deg=127.0, anteversion_deg=12.0, grid_mm=2.5):
    """A built-in right femur: closed, outward-wound triangle mesh in mm, name 'parametric_femur'.

    Shaft, neck + spherical head, greater trochanter, metaphysis, two distal condyles with an
    intercondylar notch, epicondyles and an anterior trochlear groove, as a smooth union of
    simple solids meshed by marching tetrahedra (``grid_mm`` spacing). Axes as FemurR.stl:
    +z superior, +x anterior, +y medial; the distal end at z = 0, the head top at z = length_mm.
    """
    if not 250.0 <= length_mm <= 600.0:
        raise AnatomyError(f"length_mm must be within 250-600, got {length_mm}")
    if not 12.0 <= head_radius_mm <= 35.0:
        raise AnatomyError(f"head_radius_mm must be within 12-35, got {head_radius_mm}")
    if not 55.0 <= epicondylar_width_mm <= 110.0:
        raise AnatomyError(f"epicondylar_width_mm must be within 55-110, got {epicondylar_width_mm}")
    _check_grid(grid_mm)
    return _parametric_femur(float(length_mm), float(head_radius_mm), float(epicondylar_width_mm),
                             float(neck_shaft_angle_deg), float(anteversion_deg), float(grid_mm))


@functools.lru_cache(maxsize=8)
def _parametric_femur(L, rh, W, nsa_deg, av_deg, grid_mm):
    u = W / 80.0
    off = 42.0 * u  # head offset from the shaft axis
    av = np.deg2rad(av_deg)
    head = np.array([off * np.sin(av), off * np.cos(av), L - rh])
    neck_len = off / np.sin(np.deg2rad(180.0 - nsa_deg))
    neck_base = np.array([0.0, 0.0, head[2] - neck_len * np.cos(np.deg2rad(180.0 - nsa_deg))])

    # trochlear groove: a tube following the trochlear block's sagittal (y = 0) profile, sunk
    # 5u mm below it (tube radius 9u)
    r_g, depth = 9.0 * u, 5.0 * u
    ang = np.deg2rad(np.linspace(-55.0, 62.0, 14))
    path = np.stack([2 * u + (24 * u + r_g - depth) * np.cos(ang), np.zeros_like(ang),
                     38 * u + (32 * u + r_g - depth) * np.sin(ang)], 1)

    def sdf(p):
        d = _sd_ellipsoid(p, (-10 * u, 19 * u, 25 * u), (27 * u, 13 * u, 25 * u))  # medial condyle
        d = _smin(d, _sd_ellipsoid(p, (-10 * u, -19 * u, 25 * u), (27 * u, 13 * u, 25 * u)), 3.0)  # lateral
        for sgn in (1.0, -1.0):  # epicondyles
            d = _smin(d, _sd_sphere(p, (-6 * u, sgn * (W / 2 - 8 * u), 30 * u), 8 * u), 5.0)
        d = _smin(d, _sd_ellipsoid(p, (2 * u, 0.0, 38 * u), (24 * u, 34 * u, 32 * u)), 4.0)  # trochlear block
        d = _smin(d, _sd_ellipsoid(p, (-4 * u, 0.0, 72 * u), (20 * u, 30 * u, 42 * u)), 8.0)  # metaphysis
        d = _smin(d, _sd_capsule(p, (0, 0, 60 * u), (0, 0, head[2] - 25.0), 13.5 * u), 10.0)  # shaft
        d = _smin(d, _sd_capsule(p, neck_base, head, 15.0 * u), 6.0)  # neck
        d = _smin(d, _sd_sphere(p, head, rh), 3.0)  # head
        d = _smin(d, _sd_ellipsoid(p, (-5 * u, -20 * u, head[2] - 18.0), (17 * u, 13 * u, 26 * u)), 8.0)  # greater trochanter
        groove = np.full(len(p), 1e6)
        near = (p[:, 0] > -5 * u) & (p[:, 2] < 85 * u) & (np.abs(p[:, 1]) < 2 * r_g)
        q = p[near]
        groove[near] = np.min([_sd_capsule(q, path[i], path[i + 1], r_g) for i in range(len(path) - 1)], 0)
        d = _ssub(d, groove, 2.0)  # trochlear groove
        d = _ssub(d, _sd_capsule(p, (-50 * u, 0, 5 * u), (-4 * u, 0, 8 * u), 9.0 * u), 2.0)  # intercondylar notch
        return d

    lo = (-40 * u, -W / 2 - 6, -2.0)
    hi = (max(32 * u, head[0] + rh), head[1] + rh + 2, L + 2.0)
    return read_only(_mesh_sdf(sdf, lo, hi, grid_mm, "parametric_femur"))


@functools.lru_cache(maxsize=4)
def parametric_tibia(length_mm=360.0, plateau_width_mm=76.0, grid_mm=2.5):
    """A built-in right tibia (with tuberosity and medial malleolus): +z superior, +x anterior,
    +y medial; the ankle end near z = 0, the plateau top at z = length_mm. Name 'parametric_tibia'."""
    _check_grid(grid_mm)
    L, u = float(length_mm), plateau_width_mm / 76.0

    def sdf(p):
        d = _sd_ellipsoid(p, (-2 * u, 0, L - 20), (25 * u, 38 * u, 20))  # plateau / condyles
        d = _smin(d, _sd_ellipsoid(p, (20 * u, -5 * u, L - 42), (9 * u, 11 * u, 16)), 5.0)  # tuberosity
        d = _smin(d, _sd_capsule(p, (0, 0, 40), (0, 0, L - 30), 12.0 * u), 10.0)  # shaft
        d = _smin(d, _sd_ellipsoid(p, (0, 0, 25), (20 * u, 24 * u, 22)), 8.0)  # distal end
        d = _smin(d, _sd_ellipsoid(p, (0, 20 * u, 14), (8 * u, 7 * u, 15)), 3.0)  # medial malleolus
        return d

    return read_only(_mesh_sdf(sdf, (-30 * u, -42 * u, -3.0), (32 * u, 42 * u, L + 2), grid_mm, "parametric_tibia"))


@functools.lru_cache(maxsize=4)
def parametric_fibula(length_mm=345.0, grid_mm=2.5):
    """A built-in right fibula: shaft, head and lateral malleolus, centred on z = 0. Name 'parametric_fibula'."""
    _check_grid(grid_mm)
    h = float(length_mm) / 2

    def sdf(p):
        d = _sd_capsule(p, (0, 0, -h + 25), (0, 0, h - 20), 7.0)
        d = _smin(d, _sd_ellipsoid(p, (-2, 0, h - 13), (12, 12, 13)), 6.0)  # head
        d = _smin(d, _sd_ellipsoid(p, (0, -2, -h + 18), (10, 8, 18)), 6.0)  # lateral malleolus
        return d

    return read_only(_mesh_sdf(sdf, (-16, -16, -h - 2), (16, 16, h + 2), grid_mm, "parametric_fibula"))


@functools.lru_cache(maxsize=4)
def parametric_patella(width_mm=44.0, grid_mm=1.5):
    """A built-in right patella: a flattened ellipsoid with a posterior median ridge; +x anterior
    (the articular surface faces -x), centred at the origin. Name 'parametric_patella'."""
    _check_grid(grid_mm)
    u = width_mm / 44.0

    def sdf(p):
        d = _sd_ellipsoid(p, (1 * u, 0, 0), (10 * u, 22 * u, 22 * u))
        d = _smin(d, _sd_ellipsoid(p, (-4 * u, 0, 0), (8 * u, 7 * u, 17 * u)), 3.0)  # median ridge
        return d

    return read_only(_mesh_sdf(sdf, (-14 * u, -24 * u, -24 * u), (13 * u, 24 * u, 24 * u), grid_mm, "parametric_patella"))
