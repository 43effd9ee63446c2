"""Hip-centre estimation and prior, multi-start initialisation, the register command."""

import argparse

import numpy as np
import jax.numpy as jnp
import pytest

from mreg.configs import CONFIGS_DIR
from mreg.geometry import se3
from mreg.registration.field import cached_field
from mreg.registration import hip
from mreg.registration import icp
from mreg.registration import init
from mreg.registration import register_cli
from mreg.registration import synthetic
from mreg.sim.anatomy import load_bone


@pytest.fixture(scope="module")
def mesh():
    return load_bone("femur")


@pytest.fixture(scope="module")
def field(mesh, request):
    return cached_field(mesh, voxel_mm=1.0, cache_dir=request.config.cache.mkdir("mreg_fields"))[0]


def leg_motion(T_cam_femur0, head_femur, n=12, max_deg=25.0, seed=0):
    """Poses of the femur rotated about the hip centre (fixed in the camera)."""
    rng = np.random.default_rng(seed)
    h_cam = T_cam_femur0[:3, :3] @ head_femur + T_cam_femur0[:3, 3]
    out = []
    for _ in range(n):
        R = np.asarray(se3.so3_exp(np.radians(max_deg) * rng.uniform(-1, 1, 3)), np.float64)
        D = np.eye(4)
        D[:3, :3] = R
        D[:3, 3] = h_cam - R @ h_cam
        out.append(D @ T_cam_femur0)
    return np.stack(out), h_cam


def test_femoral_head_centre_is_a_sphere_fit(mesh):
    c, r = hip.femoral_head_centre(mesh.vertices)
    assert 18.0 < r < 30.0
    on = np.abs(np.linalg.norm(mesh.vertices - c, axis=1) - r) < 1.0
    assert on.sum() > 200  # hundreds of head vertices lie within 1 mm of the sphere
    assert c[2] > mesh.vertices[:, 2].max() - 80  # proximal


def test_hip_centre_from_tracked_poses(mesh):
    head, _ = hip.femoral_head_centre(mesh.vertices)
    T0 = np.linalg.inv(synthetic.anterior_inferior_camera(mesh.vertices))
    Ts, h_cam = leg_motion(T0, head)
    est = hip.estimate_hip_centre(Ts)
    np.testing.assert_allclose(est.centre_cam, h_cam, atol=1e-6)
    np.testing.assert_allclose(est.centre_femur, head, atol=1e-6)
    distal = synthetic.distal_centre(mesh.vertices)
    est2 = hip.estimate_hip_centre(Ts, distal, method="sphere")
    np.testing.assert_allclose(est2.centre_cam, h_cam, atol=1e-5)
    # tracking noise: 0.3 mm, 0.2 deg per pose -> a few mm
    rng = np.random.default_rng(1)
    noisy = np.stack([T @ np.asarray(se3.exp(np.concatenate([0.3 * rng.standard_normal(3),
                                                             np.radians(0.2) * rng.standard_normal(3)])))
                      for T in Ts])
    est3 = hip.estimate_hip_centre(noisy)
    assert np.linalg.norm(est3.centre_cam - h_cam) < 5.0
    assert np.all(np.linalg.eigvalsh(est3.covariance_cam) > 0)
    with pytest.raises(hip.HipError, match="barely rotate"):
        hip.estimate_hip_centre(np.stack([T0] * 5))


@pytest.mark.slow
def test_hip_prior_reduces_rotation_error_of_a_weak_view(mesh, field):
    head, _ = hip.femoral_head_centre(mesh.vertices)
    # a small, noisy patch: rotation weakly constrained
    pts, T_cf = synthetic.partial_view(mesh, n_points=400, noise_mm=1.0, distal_mm=35.0, seed=3)
    T_true = np.linalg.inv(T_cf)
    h_cam = T_cf[:3, :3] @ head + T_cf[:3, 3]
    est = hip.HipCentreEstimate(h_cam + np.array([0.5, -0.5, 0.5]), head, np.eye(3) * 4.0, 0.0, 10)
    prior = hip.hip_prior(est, head, sigma_mm=2.0, weight=50.0)
    P = jnp.asarray(pts, jnp.float32)
    T0 = jnp.asarray(T_true, jnp.float32)
    cfg = icp.ICPConfig(max_iterations=60)
    free = icp.icp(field, P, None, T0, cfg=cfg)
    held = icp.icp(field, P, None, T0, prior=prior, cfg=cfg)
    c = synthetic.distal_centre(mesh.vertices)
    e_free = synthetic.pose_error(np.asarray(free.pose), T_true, c)[1]
    e_held = synthetic.pose_error(np.asarray(held.pose), T_true, c)[1]
    assert e_free > 0.3 and e_held < 0.5 * e_free, (e_free, e_held)


@pytest.mark.slow
def test_multi_start_recovers_where_a_single_run_fails(mesh, field):
    pts, T_cf = synthetic.partial_view(mesh, n_points=800, noise_mm=0.5, seed=2)
    T_true = np.linalg.inv(T_cf)
    c = synthetic.distal_centre(mesh.vertices)
    P = jnp.asarray(pts, jnp.float32)
    cfg = icp.ICPConfig(max_iterations=30)
    rng = np.random.default_rng(5)
    fails = 0
    for _ in range(6):
        T0 = synthetic.perturb(T_true, np.radians(40), 25.0, c, rng)
        single = icp.icp(field, P, None, jnp.asarray(T0, jnp.float32), cfg=cfg)
        fails += synthetic.pose_error(np.asarray(single.pose), T_true, c)[1] > 1.0
        ms = init.multi_start(field, P, None, T_guess=T0, cfg=cfg)
        e = synthetic.pose_error(np.asarray(ms.best.pose), T_true, c)
        assert e[0] < 1.0 and e[1] < 1.0, e
    assert fails >= 1  # the test is not trivial: a single run from such offsets does fail


def test_register_command(mesh, field, tmp_path, request):
    pts, T_cf = synthetic.partial_view(mesh, n_points=600, noise_mm=0.3, seed=4)
    T_true = np.linalg.inv(T_cf)
    np.savez(tmp_path / "p.npz", points=pts)
    T0 = synthetic.perturb(T_true, np.radians(5), 5, synthetic.distal_centre(mesh.vertices), np.random.default_rng(0))
    np.savetxt(tmp_path / "init.txt", T0)
    import importlib.util
    from mreg.config import load_config

    cfg = load_config(CONFIGS_DIR / "register.py",
                      [f"field.cache_dir={request.config.cache.mkdir('mreg_fields')}"])
    ap = argparse.ArgumentParser()
    register_cli.add_args(ap)
    args = ap.parse_args(["--model", mesh.source, "--points", str(tmp_path / "p.npz"), "--init", str(tmp_path / "init.txt")])
    out = register_cli.run(cfg, tmp_path, args)
    assert out["ok"] and synthetic.pose_error(np.asarray(out["T_model_points"]), T_true)[1] < 0.1
    assert (tmp_path / "T_model_points.txt").is_file()
    from mreg.config import UserError

    bad = ap.parse_args(["--model", mesh.source, "--points", str(tmp_path / "missing.npz")])
    with pytest.raises(UserError, match="not found"):
        register_cli.run(cfg, tmp_path, bad)


@pytest.mark.slow
def test_register_through_the_cli_with_automatic_init(mesh, field, tmp_path, request, monkeypatch):
    from mreg import cli

    # points in a frame roughly aligned with the model (the view mapped to the model, rotated 30 deg): the
    # multi-start about the identity (the default, "global", expects camera-frame points)
    pts, T_cf = synthetic.partial_view(mesh, n_points=800, noise_mm=0.3, seed=6)
    c = synthetic.distal_centre(mesh.vertices)
    T_off = synthetic.perturb(np.eye(4), np.radians(30), 10.0, c, np.random.default_rng(3))
    T_pts_cam = T_off @ np.linalg.inv(T_cf)
    p = pts @ T_pts_cam[:3, :3].T + T_pts_cam[:3, 3]
    import open3d as o3d

    o3d.io.write_point_cloud(str(tmp_path / "p.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)))
    monkeypatch.setitem(cli.COMMANDS, "register", ("mreg.registration.register_cli:run", "register.py",
                                                   "register a point set to a mesh", register_cli.add_args))
    rc = cli.main(["register", "--model", mesh.source, "--points", str(tmp_path / "p.ply"), "--out", str(tmp_path / "o"),
                   f"--config.field.cache_dir={request.config.cache.mkdir('mreg_fields')}", "--config.init_method=multi_start"])
    assert rc == 0
    import json

    out = json.loads((tmp_path / "o" / "results.json").read_text())
    assert out["ok"] and out["initialisation"].startswith("multi-start")
    T_true = np.linalg.inv(T_off)  # T_model_points
    e = synthetic.pose_error(np.asarray(out["T_model_points"]), T_true, c)
    assert e[0] < 0.5 and e[1] < 0.5, e
