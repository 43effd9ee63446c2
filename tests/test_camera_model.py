import numpy as np

from mreg.geometry import camera
from mreg.geometry.normals import point_map_normals


def test_deproject_project_round_trip_integer_pixel_centres():
    K = camera.intrinsics_matrix(470.0, 471.0, 319.3, 181.2)
    rng = np.random.default_rng(0)
    depth = rng.uniform(300, 700, size=(36, 64))
    xyz = camera.deproject_depth(depth, K)
    uv = camera.project(xyz, K)
    u, v = camera.pixel_grid(36, 64)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    # the principal point pixel looks straight down the optical axis
    K2 = camera.intrinsics_matrix(500.0, 500.0, 10.0, 5.0)
    p = camera.deproject_depth(np.full((12, 24), 400.0), K2)
    np.testing.assert_allclose(p[5, 10], [0, 0, 400.0])


def test_point_map_normals_of_a_tilted_plane():
    K = camera.intrinsics_matrix(400.0, 400.0, 40.0, 30.0)
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    d = camera.ray_directions(60, 80, K)
    # plane n . p = -500  ->  z = -500 / (n . d)
    z = -500.0 / (d @ n_true)
    xyz = d * z[..., None]
    valid = np.ones((60, 80), bool)
    valid[10, 10] = False
    n, ok = point_map_normals(xyz, valid)
    assert not ok[10, 10] and not ok[10, 11] and not ok[0, 5]
    np.testing.assert_allclose(n[ok], np.broadcast_to(n_true, n[ok].shape), atol=1e-9)
