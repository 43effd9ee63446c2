"""Global registration from scratch: the prior's rotations, the bone model in any file frame, recovered poses of
camera-frame views, refusals, padding to size buckets (one compilation per bucket), the register command."""

import argparse
import json

import numpy as np
import jax.numpy as jnp
import pytest
from scipy.spatial.transform import Rotation

from mreg.configs import CONFIGS_DIR
from mreg.io.mesh import Mesh, MeshError, to_open3d
from mreg.registration import bone_model
from mreg.registration import field
from mreg.registration import global_init
from mreg.registration import icp
from mreg.registration import register_cli
from mreg.registration import synthetic
from mreg.sim import anatomy
from mreg.sim.d415 import expected_depth_noise_mm


def random_rigid(seed):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = np.random.default_rng(seed).uniform(-300, 300, 3)
    return T


@pytest.fixture(scope="module")
def cache(request):
    return request.config.cache.mkdir("mreg_fields")


@pytest.fixture(scope="module")
def femur():
    return anatomy.load_bone("femur")


@pytest.fixture(scope="module")
def moved_model(femur, cache):
    """The femur in another file frame (a random rigid transform of its file)."""
    return bone_model.load_bone_model(femur.transformed(random_rigid(7)), cache_dir=cache)


def camera_view(model, seed, n_points=3000):
    rng = np.random.default_rng(seed)
    T_fc = synthetic.setup_camera(model.frame, rng)
    pts, _ = synthetic.partial_view(model.mesh, T_fc, n_points=n_points, noise_mm=expected_depth_noise_mm, seed=seed,
                            axis=model.frame.mechanical_axis)
    return pts.astype(np.float32), T_fc


def test_prior_rotations_are_camera_frames_about_the_nominal_view():
    cfg = global_init.GlobalConfig(n_directions=5, n_rolls=4, cap_deg=40.0)
    R = global_init.prior_rotations_anat(cfg)
    assert R.shape == (20, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    a = np.radians(cfg.prior_tilt_deg)
    nominal = -np.array([0.0, np.cos(a), -np.sin(a)])  # towards the bone: -anterior tilted distally
    np.testing.assert_allclose(R[0, :, 2], nominal, atol=1e-12)
    assert R[0, 2, 1] < -0.8  # image up (-y_cam) towards the hip (+z anat)
    ang = np.degrees(np.arccos(np.clip(R[:, :, 2] @ nominal, -1, 1)))
    assert ang.max() == pytest.approx(40.0, abs=1e-6) and ang.min() == pytest.approx(0.0, abs=1e-6)
    # the four rolls of a direction turn about its optical axis by quarter turns
    np.testing.assert_allclose(R[1, :, 2], R[0, :, 2], atol=1e-12)
    assert R[2, :, 1] @ R[0, :, 1] == pytest.approx(-1.0)


def test_bone_model_cuts_the_field_along_the_mechanical_axis(femur, moved_model, cache):
    m0 = bone_model.load_bone_model(femur, cache_dir=cache)
    T = random_rigid(7)
    # the same distal vertices in either file frame, and a field that agrees once mapped
    np.testing.assert_allclose(moved_model.distal_vertices, m0.distal_vertices @ T[:3, :3].T + T[:3, 3], atol=1e-9)
    np.testing.assert_allclose(moved_model.distal_centre, T[:3, :3] @ m0.distal_centre + T[:3, 3], atol=1e-3)
    rng = np.random.default_rng(0)
    x0 = m0.distal_vertices[rng.choice(len(m0.distal_vertices), 300)] + rng.normal(0, 3.0, (300, 3))
    q0, _, in0 = field.lookup_nearest(m0.field, jnp.asarray(x0, jnp.float32))
    q1, _, in1 = field.lookup_nearest(moved_model.field, jnp.asarray(x0 @ T[:3, :3].T + T[:3, 3], jnp.float32))
    both = np.asarray(in0 & in1)
    assert both.mean() > 0.95
    d0 = np.linalg.norm(np.asarray(q0) - x0, axis=1)
    d1 = np.linalg.norm(np.asarray(q1) - (x0 @ T[:3, :3].T + T[:3, 3]), axis=1)
    assert np.abs(d0 - d1)[both].max() < 1.8  # two voxel grids (1 mm) in different orientations
    assert m0.field_path != moved_model.field_path


def test_bad_models_give_clear_errors(femur, cache, tmp_path):
    with pytest.raises(MeshError, match="wrong units"):
        bone_model.load_bone_model(Mesh(vertices=femur.vertices * 0.1, triangles=femur.triangles), cache_dir=cache)
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(tmp_path / "cm.stl"), to_open3d(Mesh(femur.vertices * 0.1, femur.triangles)))
    with pytest.raises(MeshError, match="plausible size"):
        bone_model.load_bone_model(tmp_path / "cm.stl", cache_dir=cache)
    tibia = anatomy.load_bone("tibia")
    with pytest.raises(MeshError, match="not usable as a right femur"):
        bone_model.load_bone_model(tibia, cache_dir=cache)
    with pytest.raises(MeshError, match="not found"):
        bone_model.load_bone_model(tmp_path / "missing.stl", cache_dir=cache)


@pytest.mark.slow
def test_recovers_camera_frame_views_of_a_model_in_another_file_frame(moved_model):
    for seed in range(6):
        pts, T_true = camera_view(moved_model, seed)
        g = global_init.global_register(moved_model, pts)
        e = synthetic.pose_error(g.T_femur_cam, T_true, moved_model.distal_centre)
        assert e[0] < 1.5 and e[1] < 1.5, (seed, e)
        assert g.decision.accept, g.decision.reasons
        assert g.n_hypotheses == 24 * 12 + 1 and g.method in ("prior", "fpfh")
        assert g.runner_up_cost_mm > g.candidate_costs[0]


@pytest.mark.slow
def test_blob_refused_from_scratch(moved_model):
    rng = np.random.default_rng(0)
    blob = (np.array([0.0, 0.0, 500.0]) + rng.uniform(-1.0, 1.0, (40, 3))).astype(np.float32)
    g = global_init.global_register(moved_model, blob)
    assert not g.decision.accept and any("compact" in r for r in g.decision.reasons)


@pytest.mark.slow
def test_padding_leaves_the_result_unchanged_and_reuses_one_compilation(moved_model):
    pts, T_true = camera_view(moved_model, 11, n_points=1500)
    T0 = jnp.asarray(synthetic.perturb(T_true, np.radians(4.0), 3.0, moved_model.distal_centre, np.random.default_rng(0)),
                     jnp.float32)
    plain = icp.to_numpy(icp.icp(moved_model.field, jnp.asarray(pts), None, T0))
    pp, wp = icp.pad_points(pts)
    assert pp.shape == (2048, 3) and wp.sum() == 1500 and np.all(pp[1500:] == 0)
    padded = icp.to_numpy(icp.icp(moved_model.field, jnp.asarray(pp), jnp.asarray(wp), T0))
    np.testing.assert_allclose(padded.pose, plain.pose, atol=1e-3)
    assert padded.n_valid == plain.n_valid == 1500 and padded.n_inliers == plain.n_inliers
    assert padded.rmse_mm == pytest.approx(float(plain.rmse_mm), rel=1e-3)
    before = icp.icp._cache_size()
    for n in (1100, 1900):
        pp, wp = icp.pad_points(pts[:n])
        icp.icp(moved_model.field, jnp.asarray(pp), jnp.asarray(wp), T0).pose.block_until_ready()
    assert icp.icp._cache_size() == before  # both counts fall in the 2048 bucket compiled above
    assert icp.bucket_size(2049) == 4096 and icp.bucket_size(40000) == 65536
    with pytest.raises(icp.RegistrationError):
        icp.pad_points(pts[:, :2])


def test_register_config_values_are_the_code_defaults():
    from mreg.config import load_config
    from mreg.registration import decision

    cfg = load_config(CONFIGS_DIR / "register.py")
    for block, defaults in (("icp", icp.ICPConfig()), ("global_init", global_init.GlobalConfig()), ("decision", decision.DecisionConfig())):
        for k in cfg[block].keys():
            assert cfg[block][k] == getattr(defaults, k), (block, k)
    assert set(cfg.global_init.keys()) == set(global_init.GlobalConfig._fields) - {"icp", "decision"}
    assert set(cfg.decision.keys()) == set(decision.DecisionConfig._fields)


@pytest.mark.slow
def test_register_command_from_scratch_in_another_file_frame(moved_model, cache, tmp_path):
    import open3d as o3d

    from mreg.config import load_config

    o3d.io.write_triangle_mesh(str(tmp_path / "femur_moved.stl"), to_open3d(moved_model.mesh))
    pts, T_true = camera_view(moved_model, 21)
    np.savez(tmp_path / "p.npz", points=pts)
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "blob.npz", points=(np.array([0.0, 0.0, 500.0]) + rng.uniform(-1, 1, (40, 3))).astype(np.float32))
    cfg = load_config(CONFIGS_DIR / "register.py",
                      [f"field.cache_dir={cache}"])
    ap = argparse.ArgumentParser()
    register_cli.add_args(ap)
    args = ap.parse_args(["--model", str(tmp_path / "femur_moved.stl"), "--points", str(tmp_path / "p.npz")])
    out = register_cli.run(cfg, tmp_path, args)
    json.dumps(out, allow_nan=False)  # strict JSON: no inf / nan
    assert out["ok"] and out["accepted"] and out["reasons"] == [] and out["initialisation"].startswith("global")
    e = synthetic.pose_error(np.asarray(out["T_model_points"]), T_true, moved_model.distal_centre)
    assert e[0] < 1.5 and e[1] < 1.5, e
    args = ap.parse_args(["--model", str(tmp_path / "femur_moved.stl"), "--points", str(tmp_path / "blob.npz")])
    out = register_cli.run(cfg, tmp_path, args)
    assert not out["ok"] and not out["accepted"] and out["reasons"]


def test_prior_hypotheses_put_the_points_centroid_on_the_visible_centroid(moved_model):
    cfg = global_init.GlobalConfig(n_directions=3, n_rolls=2)
    rng = np.random.default_rng(0)
    pts = rng.normal(0.0, 10.0, (200, 3)) + [0.0, 0.0, 500.0]
    w = rng.uniform(0.5, 1.0, 200)
    T = global_init.prior_hypotheses(moved_model, pts, w, cfg)
    pbar = (w[:, None] * pts).sum(0) / w.sum()
    R = moved_model.frame.T_femur_anat[:3, :3] @ global_init.prior_rotations_anat(cfg)
    np.testing.assert_allclose(T[:, :3, :3], R, atol=1e-12)
    c = global_init.visible_centroids(moved_model, R[:, :, 2])
    np.testing.assert_allclose(T[:, :3, :3] @ pbar + T[:, :3, 3], c, atol=1e-9)
    # a camera in front of the knee sees the anterior surface: the centroid lies anterior of the distal centre
    ant = moved_model.frame.anterior_axis
    assert (c[0] - moved_model.distal_centre) @ ant > 10.0


def test_trimmed_rms_caps_residuals_and_counts_outside_points(moved_model):
    rng = np.random.default_rng(1)
    surf = moved_model.distal_vertices[rng.choice(len(moved_model.distal_vertices), 400)]
    far = np.full((100, 3), 1e4)  # outside the field
    pts = np.concatenate([surf, far]).astype(np.float32)
    w = np.ones(len(pts), np.float32)
    cost = global_init.trimmed_rms_mm(moved_model.field, jnp.asarray(pts), jnp.asarray(w), jnp.eye(4)[None], 5.0)
    # vertices lie on the surface (residual ~0 up to the voxel lookup), the 100 outside points count 5 mm each
    assert float(cost[0]) == pytest.approx(np.sqrt(100 * 25.0 / 500), rel=0.05)
    w[400:] = 0.0
    assert float(global_init.trimmed_rms_mm(moved_model.field, jnp.asarray(pts), jnp.asarray(w), jnp.eye(4)[None], 5.0)[0]) < 0.2
