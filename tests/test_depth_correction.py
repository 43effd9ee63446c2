"""The per-device depth correction: its model, its fit, its sampling of a mesh, its file."""

import jax
import numpy as np
import pytest

from mreg.data import depth_correction
from mreg.geometry import se3_np

T_DEPTH_COLOUR = se3_np.translation([-15.0, 0.1, 0.3])  # the D415's depth imager ~15 mm left of colour


def smooth_bias(x, y):
    """A wavy bias (mm at 500 mm) over normalised depth-imager coordinates."""
    return 1.5 * np.sin(4.0 * x + 0.5) * np.cos(5.0 * y) + 0.8 * x


def correction_of(bias_fn, grid_shape=(36, 64)):
    gy, gx = grid_shape
    xs, ys = np.linspace(-0.66, 0.66, gx), np.linspace(-0.38, 0.38, gy)
    b = bias_fn(xs[None, :], ys[:, None]).astype(np.float32)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return depth_correction.DepthCorrection(bias_mm=b, x_range=f32((-0.66, 0.66)), y_range=f32((-0.38, 0.38)), z_ref_mm=f32(500.0),
                              T_depth_colour=f32(T_DEPTH_COLOUR), T_colour_depth=f32(se3_np.inverse(T_DEPTH_COLOUR)))


def distorted(points_colour, bias_fn):
    """Colour-frame points read by a unit with the bias field: moved along the depth ray by +e."""
    p = se3_np.transform_points(T_DEPTH_COLOUR, points_colour)
    e = bias_fn(p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]) * (p[:, 2] / 500.0) ** 2
    p = p * ((p[:, 2] + e) / p[:, 2])[:, None]
    return se3_np.transform_points(se3_np.inverse(T_DEPTH_COLOUR), p)


def scene_points(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(400.0, 1000.0, n)
    x = rng.uniform(-0.5, 0.5, n) * z
    y = rng.uniform(-0.3, 0.3, n) * z
    return np.stack([x, y, z], 1)


def test_apply_removes_the_error_it_models():
    truth = scene_points()
    read = distorted(truth, smooth_bias)
    corr = correction_of(smooth_bias, grid_shape=(150, 260))
    fixed = np.asarray(depth_correction.apply(corr, read.astype(np.float32), np.ones(len(read), bool)))
    # the grid's bilinear interpolation error is the only residual (the field's curvature over a cell)
    assert np.abs(fixed - truth).max() < 0.05
    assert np.abs(read - truth).max() > 3.0


def test_zero_correction_and_invalid_points_are_unchanged():
    pts = scene_points(500).astype(np.float32)
    corr = correction_of(lambda x, y: 0.0 * x * y)
    np.testing.assert_allclose(np.asarray(depth_correction.apply(corr, pts, np.ones(500, bool))), pts, atol=2e-3)
    moved = np.asarray(depth_correction.apply(correction_of(smooth_bias), pts, np.zeros(500, bool)))
    np.testing.assert_array_equal(moved, pts)


def test_apply_jits_on_point_maps_as_eagerly():
    rng = np.random.default_rng(1)
    xyz = scene_points(64 * 48, 1).reshape(48, 64, 3).astype(np.float32)
    valid = rng.random((48, 64)) > 0.2
    corr = correction_of(smooth_bias)
    eager = np.asarray(depth_correction.apply(corr, xyz, valid))
    jitted = np.asarray(jax.jit(depth_correction.apply)(corr, xyz, valid))
    np.testing.assert_allclose(jitted, eager, atol=1e-3)
    assert eager.shape == xyz.shape


@pytest.mark.slow
def test_fit_recovers_a_smooth_field_from_samples():
    rng = np.random.default_rng(2)
    n = 60000
    x, y = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.3, 0.3, n)
    z = rng.uniform(400.0, 1000.0, n)
    dz = smooth_bias(x, y) * (z / 500.0) ** 2 + rng.normal(0.0, 0.5, n)  # with the D415's random noise
    corr = depth_correction.fit(np.stack([x, y, z, dz], 1), T_DEPTH_COLOUR)
    xs, ys = np.meshgrid(np.linspace(-0.45, 0.45, 30), np.linspace(-0.25, 0.25, 20))
    p = np.stack([xs.ravel() * 500, ys.ravel() * 500, np.full(xs.size, 500.0)], 1)
    got = np.asarray(depth_correction.error_mm(corr, p.astype(np.float32)))
    want = smooth_bias(xs.ravel(), ys.ravel())
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.1 * np.sqrt(np.mean(want ** 2))


def test_fit_leaves_unobserved_nodes_near_zero():
    rng = np.random.default_rng(3)
    n = 20000
    x, y = rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)  # samples only near the centre
    z = rng.uniform(400.0, 800.0, n)
    corr = depth_correction.fit(np.stack([x, y, z, np.full(n, 2.0) * (z / 500.0) ** 2], 1), T_DEPTH_COLOUR)
    b = np.asarray(corr.bias_mm)
    assert abs(b[18, 32] - 2.0) < 0.2
    assert np.abs(b[:, :3]).max() < 0.5 and np.abs(b[:, -3:]).max() < 0.5  # far edges: no evidence, no bias


def test_fit_refuses_bad_samples():
    with pytest.raises(depth_correction.DepthCorrectionError, match=r"\(N, 4\)"):
        depth_correction.fit(np.zeros((100, 3)), T_DEPTH_COLOUR)
    with pytest.raises(depth_correction.DepthCorrectionError, match="too few"):
        depth_correction.fit(np.zeros((5, 4)), T_DEPTH_COLOUR)


class _Mesh:
    def __init__(self, vertices, triangles):
        self.vertices, self.triangles = vertices, triangles


def test_depth_samples_read_the_bias_of_a_plane():
    """A plane 600 mm in front of the camera, read with the bias: each sample's dz is the bias at its ray."""
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(800.0, 600.0, 1.0)
    box.translate((-400.0, -300.0, 0.0))
    mesh = _Mesh(np.asarray(box.vertices), np.asarray(box.triangles))
    T_cam_plane = se3_np.translation([0.0, 0.0, 600.0])
    H, W = 36, 64
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    truth = rays * 600.0  # the plane z = 600 in the colour frame
    read = distorted(truth.reshape(-1, 3), smooth_bias).reshape(H, W, 3)
    s = depth_correction.depth_samples(read, np.ones((H, W), bool), T_cam_plane, mesh, T_DEPTH_COLOUR)
    assert len(s) > 0.9 * H * W
    p_depth = s[:, :3].copy()
    want = smooth_bias(s[:, 0], s[:, 1]) * (s[:, 2] / 500.0) ** 2
    # the read point's ray differs from the true point's by the colour-depth baseline's parallax only
    assert np.sqrt(np.mean((s[:, 3] - want) ** 2)) < 0.1 * np.sqrt(np.mean(want ** 2))
    assert np.all(np.isfinite(p_depth))
    exact = depth_correction.depth_samples(truth, np.ones((H, W), bool), T_cam_plane, mesh, T_DEPTH_COLOUR)
    assert np.abs(exact[:, 3]).max() < 0.01


def test_save_load_round_trip_and_clear_errors(tmp_path):
    corr = correction_of(smooth_bias)
    depth_correction.save(corr, tmp_path / "c.npz")
    back = depth_correction.load(tmp_path / "c.npz")
    for a, b in zip(corr, back):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(depth_correction.DepthCorrectionError, match="not found"):
        depth_correction.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(depth_correction.DepthCorrectionError, match="not a depth correction"):
        depth_correction.load(tmp_path / "other.npz")


def _sphere_views(T_error, n_views=12, seed=4):
    """Point maps of a 40 mm sphere from several poses, read through extrinsics off by T_error."""
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(40.0, resolution=60)
    mesh = _Mesh(np.asarray(sphere.vertices), np.asarray(sphere.triangles))
    scene = depth_correction._scene(mesh)
    rng = np.random.default_rng(seed)
    H, W = 72, 128
    K = np.array([[120.0, 0, (W - 1) / 2], [0, 120.0, (H - 1) / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1).reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    captures, poses = [], []
    for _ in range(n_views):
        z = rng.uniform(400.0, 900.0)
        T_cam_obj = se3_np.translation([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.15, 0.15) * z, z])
        T_obj_cam = se3_np.inverse(T_cam_obj)
        o = np.broadcast_to(T_obj_cam[:3, 3], dirs.shape)
        rays = np.concatenate([o, dirs @ T_obj_cam[:3, :3].T], 1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        mask = np.isfinite(t)
        xyz = np.zeros((H * W, 3))
        xyz[mask] = se3_np.transform_points(T_error, dirs[mask] * t[mask, None])
        captures.append((xyz.reshape(H, W, 3), mask.reshape(H, W)))
        poses.append(T_cam_obj)
    return captures, poses, mesh


def test_fit_extrinsics_recovers_a_rigid_error_of_the_point_cloud():
    T_error = se3_np.exp(np.array([0.8, -0.5, 0.6, 0.002, -0.004, 0.003]))  # ~1 mm, ~0.3 deg
    captures, poses, mesh = _sphere_views(T_error)
    points = [xyz[mask] for xyz, mask in captures]  # the depth frame = the colour frame here
    T = depth_correction.fit_extrinsics(points, poses, mesh, np.eye(4))
    D = T @ T_error  # T undoes the error: identity
    assert np.linalg.norm(D[:3, 3]) < 0.1 and se3_np.rotation_angle_deg(D[:3, :3]) < 0.02


@pytest.mark.slow
def test_calibrate_finds_the_extrinsic_error_with_no_bias():
    T_error = se3_np.exp(np.array([0.6, 0.4, -0.5, -0.003, 0.002, 0.002]))
    captures, poses, mesh = _sphere_views(T_error)
    corr = depth_correction.calibrate(captures, poses, mesh, np.eye(4), rounds=2, grid_shape=(9, 16))
    assert np.abs(np.asarray(corr.bias_mm)).max() < 0.3
    D = np.asarray(corr.T_colour_depth, np.float64) @ T_error
    assert np.linalg.norm(D[:3, 3]) < 0.3 and se3_np.rotation_angle_deg(D[:3, :3]) < 0.05
