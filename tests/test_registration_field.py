"""Closest-point field: agreement with brute force, cache round trip, lookups; the brute-force NN oracle."""

import numpy as np
import jax.numpy as jnp
import pytest

from mreg.registration import correspondences
from mreg.registration import field
from mreg.registration import kernels
from mreg.sim.anatomy import load_bone


@pytest.fixture(scope="module")
def mesh():
    return load_bone("femur")


@pytest.fixture(scope="module")
def small_field(mesh):
    # a coarse field over the distal 40 mm: quick to build
    return field.build_field(mesh.vertices, mesh.triangles, voxel_mm=2.0, length_mm=40.0, margin_mm=6.0)


def test_brute_force_nn_matches_numpy():
    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 10, (200, 3)).astype(np.float32)
    t = rng.uniform(-10, 10, (3000, 3)).astype(np.float32)
    i, d2 = correspondences.brute_force_nn(jnp.asarray(p), jnp.asarray(t), chunk=512)  # 3000 not a multiple of 512
    dd = ((p[:, None] - t[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(np.asarray(i), dd.argmin(1))
    np.testing.assert_allclose(np.asarray(d2), dd.min(1), rtol=1e-5)


@pytest.mark.slow
def test_field_agrees_with_brute_force_within_half_a_voxel_diagonal(mesh, small_field):
    fld = small_field
    rng = np.random.default_rng(1)
    lo = np.asarray(fld.origin)
    hi = lo + (np.asarray(fld.shape) - 1) * float(fld.voxel_mm)
    x = rng.uniform(lo, hi, (400, 3))
    exact, _, _ = field.mesh_closest_points(mesh.vertices, mesh.triangles, x)
    half_diag = 0.5 * np.sqrt(3) * float(fld.voxel_mm)
    for lookup in (field.lookup_nearest, field.lookup_trilinear):
        q, n, inside = (np.asarray(a) for a in lookup(fld, jnp.asarray(x, jnp.float32)))
        assert inside.mean() > 0.95
        # the looked-up closest point is within half a voxel diagonal of the true one's distance
        d_field = np.linalg.norm(x - q, axis=1)[inside]
        d_true = np.linalg.norm(x - exact, axis=1)[inside]
        err = np.abs(d_field - d_true)
        if lookup is field.lookup_nearest:  # a voxel centre is within half a diagonal of any point in its voxel
            assert np.all(err <= half_diag + 1e-3)
        else:  # blended points are not on the surface in concave corners; still close on average
            assert np.median(err) < 0.1 * half_diag and np.quantile(err, 0.95) < 2 * half_diag
        np.testing.assert_allclose(np.linalg.norm(n[inside], axis=1), 1.0, atol=1e-4)
    # brute force over densely sampled surface points as an independent oracle for the distances
    q, _, inside = (np.asarray(a) for a in field.lookup_nearest(fld, jnp.asarray(x, jnp.float32)))
    import open3d as o3d
    from mreg.io.mesh import to_open3d

    o3d.utility.random.seed(0)
    dense = np.asarray(to_open3d(mesh).sample_points_uniformly(200_000).points)
    _, d2 = correspondences.brute_force_nn(jnp.asarray(x, jnp.float32), jnp.asarray(dense, jnp.float32))
    d_bf = np.sqrt(np.asarray(d2))[inside]
    d_field = np.linalg.norm(x - q, axis=1)[inside]
    assert np.all(d_field <= d_bf + half_diag + 1e-3)
    assert np.all(d_bf <= d_field + half_diag + 1.0)  # dense sampling has ~0.5 mm spacing


def test_outside_points_are_reported(small_field):
    fld = small_field
    far = jnp.asarray([[1e4, 0, 0], [np.nan, 0, 0]], jnp.float32) + fld.origin
    _, _, inside = field.lookup_nearest(fld, far)
    assert not np.any(np.asarray(inside))
    _, _, inside = field.lookup_nearest_soa(fld, far.T)
    assert not np.any(np.asarray(inside))


@pytest.mark.slow
def test_soa_lookup_equals_row_lookup(small_field):
    x = small_field.origin + jnp.asarray(np.random.default_rng(3).uniform(0, 40, (100, 3)), jnp.float32)
    a = field.lookup_nearest(small_field, x)
    b = field.lookup_nearest_soa(small_field, x.T)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]).T)
    np.testing.assert_array_equal(np.asarray(a[2]), np.asarray(b[2]))


def test_cache_round_trip(mesh, tmp_path):
    class Small:  # a small mesh: the distal end cropped to its triangles
        pass

    keep = np.flatnonzero(mesh.vertices[:, 2] < mesh.vertices[:, 2].min() + 30)
    tri = mesh.triangles[np.all(np.isin(mesh.triangles, keep), 1)]
    remap = -np.ones(len(mesh.vertices), np.int64)
    remap[keep] = np.arange(len(keep))
    m = Small()
    m.vertices, m.triangles = mesh.vertices[keep], remap[tri]
    f1, p1 = field.cached_field(m, voxel_mm=3.0, region="full", margin_mm=3.0, cache_dir=tmp_path)
    assert p1.is_file()
    f2, p2 = field.cached_field(m, voxel_mm=3.0, region="full", margin_mm=3.0, cache_dir=tmp_path)
    assert p1 == p2
    for a, b in zip(f1, f2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    _, p3 = field.cached_field(m, voxel_mm=2.5, region="full", margin_mm=3.0, cache_dir=tmp_path)
    assert p3 != p1  # different grid, different key
    with pytest.raises(field.FieldError, match="does not match"):
        field.load_field(p1, expect_key="0" * 20)


def test_kernel_weights():
    r = jnp.asarray([0.0, 0.5, 1.0, 2.0, 4.0])
    np.testing.assert_allclose(kernels.kernel_weight(r, "l2"), 1.0)
    np.testing.assert_allclose(kernels.kernel_weight(r, "huber", 1.0), [1, 1, 1, 0.5, 0.25])
    np.testing.assert_allclose(kernels.kernel_weight(r, "tukey", 2.0), [1, (1 - 1 / 16) ** 2, (1 - 0.25) ** 2, 0, 0])
    np.testing.assert_allclose(kernels.kernel_weight(r, "geman_mcclure", 1.0), 1 / (1 + r ** 2) ** 2, rtol=1e-6)
    with pytest.raises(kernels.KernelError):
        kernels.kernel_weight(r, "cauchyy")


def test_bricked_table_round_trips_and_lookups_index_the_row_major_grid():
    rng = np.random.default_rng(4)
    shape = (5, 7, 9)  # no axis a multiple of the brick edge: exercises the padding
    table = rng.normal(size=(int(np.prod(shape)), 6)).astype(np.float32)
    fld = field.make_field(table, np.array([-3.0, 2.0, 10.0]), 1.5, shape)
    np.testing.assert_array_equal(field.rowmajor_table(fld), table)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    x = np.asarray(fld.origin) + 1.5 * ijk + rng.uniform(-0.7, 0.7, ijk.shape)  # within each voxel
    q, n, inside = field.lookup_nearest(fld, jnp.asarray(x, jnp.float32))
    flat = (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]
    assert np.all(np.asarray(inside))
    np.testing.assert_array_equal(np.asarray(q), table[flat, :3])
    np.testing.assert_array_equal(np.asarray(n), table[flat, 3:])
