"""The NumPy geometry layer: look_at's camera convention, interpolation, the sphere fit, normals."""

import numpy as np
import pytest

from mreg.geometry import se3_np
from mreg.geometry.fitting import fit_sphere
from mreg.geometry.normals import point_cloud_normals, triangle_normals, vertex_normals
from mreg.geometry.se3_np import GeometryError


def test_fit_sphere_recovers_analytic_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > 0.2]  # a cap only, as on the femoral head
    for steps in (0, 10):
        c, r, rms = fit_sphere(np.array([10.0, -5.0, 80.0]) + 23.0 * d, geometric_steps=steps)
        assert np.allclose(c, [10.0, -5.0, 80.0]) and r == pytest.approx(23.0) and rms < 1e-9
    with pytest.raises(GeometryError, match="at least 4"):
        fit_sphere(np.zeros((3, 3)))


def test_look_at_is_x_right_y_down_z_forward():
    T = se3_np.look_at([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0])  # forward: towards the target
    np.testing.assert_allclose(R[:, 1], [0.0, -1.0, 0.0])  # image down: against image_up
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 500.0])
    rolled = se3_np.look_at([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], roll_rad=np.pi / 2)
    np.testing.assert_allclose(rolled[:3, 2], R[:, 2], atol=1e-15)
    np.testing.assert_allclose(rolled[:3, 0], R[:, 1], atol=1e-15)
    with pytest.raises(GeometryError, match="parallel"):
        se3_np.look_at([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])


def test_interpolate_keeps_a_shared_pivot_fixed():
    pivot = np.array([10.0, 20.0, 400.0])
    T0 = se3_np.rotation_about_line(pivot, [0.0, 1.0, 0.0], 0.1)
    T1 = se3_np.rotation_about_line(pivot, [1.0, 0.0, 1.0], 0.7)
    mids = se3_np.interpolate(np.stack([T0, T0]), np.stack([T1, T1]), np.array([0.25, 0.5]))
    np.testing.assert_allclose(se3_np.transform_points(mids, pivot[None])[:, 0], [pivot, pivot], atol=1e-10)


def test_normals_of_a_tetrahedron_point_outward():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    centre = v.mean(0)
    tn = triangle_normals(v, f)
    assert np.all(np.einsum("ij,ij->i", tn, v[f].mean(1) - centre) > 0)
    vn = vertex_normals(v, f)
    assert np.all(np.einsum("ij,ij->i", vn, v - centre) > 0)
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1.0)
    rng = np.random.default_rng(1)
    sphere = se3_np.unit(rng.normal(size=(500, 3))) * 30.0
    n = point_cloud_normals(sphere)
    assert np.all(np.einsum("ij,ij->i", n, se3_np.unit(sphere)) > 0.95)
