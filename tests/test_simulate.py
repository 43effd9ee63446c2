"""The integrated simulator: exact geometry with noise off, ground truth, tracker chain, command."""

import json

import numpy as np
import open3d as o3d
import pytest

from mreg import cli
from mreg.geometry import se3_np
from mreg.config import load_config
from mreg.io.frames import LABELS, load_frame
from mreg.io.mesh import to_open3d
from mreg.sim import capture, optical_tracker, scene
from mreg.sim.run import protocol_frames

CFG = "mreg/configs/simulate.py"


@pytest.fixture(scope="module")
def bench():
    cfg = load_config(CFG, ["camera.noise=False", "static.n_poses=2", "static.frames_per_pose=1", "tracker.probe_points=300"])
    return cfg, capture.make_bench(cfg, 0)


@pytest.fixture(scope="module")
def frames(bench):
    cfg, b = bench
    specs = protocol_frames(b, cfg)
    rc = capture.raycaster_for(b, np.eye(4))
    out = []
    for i, s in enumerate(specs):
        out.append(capture.capture_frame(b, s["T_world_cam"], s["T_world_femur"], rng=np.random.default_rng(i), raycaster=rc))
    return out


def _distance_to(meshes_cam, pts):
    sc = o3d.t.geometry.RaycastingScene()
    for m in meshes_cam:
        sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(to_open3d(m)))
    return sc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


@pytest.mark.slow
def test_noise_off_every_valid_pixel_lies_on_the_mesh_its_label_names(bench, frames):
    _, b = bench
    checked = 0
    for f in frames:
        T_cam_femur = f["T_cam_femur"]
        for name in ("femur", "tibia", "patella", "soft_tissue", "instrument"):
            parts = [p.mesh.transformed(T_cam_femur) for p in b.parts if p.label == LABELS[name]]
            sel = f["valid"] & (f["label"] == LABELS[name])
            if not sel.any():
                continue
            d = _distance_to(parts, f["xyz"][sel])
            # float32 ray casting at ~300-700 mm: the point map is exact to ~1e-3 mm
            assert np.percentile(d, 99.9) < 0.01, (name, np.percentile(d, [50, 99.9, 100]))
            checked += sel.sum()
        assert (f["valid"] & (f["label"] == LABELS["femur"])).sum() > 300
    assert checked > 10000


@pytest.mark.slow
def test_ground_truth_pose_maps_the_femur_mesh_onto_its_pixels(bench, frames):
    _, b = bench
    f = frames[0]
    sel = f["valid"] & (f["label"] == LABELS["femur"])
    T_femur_cam = np.linalg.inv(f["T_cam_femur"])
    p_femur = f["xyz"][sel] @ T_femur_cam[:3, :3].T + T_femur_cam[:3, 3]
    d = _distance_to([b.knee.meshes["femur"]], p_femur)
    assert np.percentile(d, 99.9) < 0.01


def test_tracker_chain_recovers_the_ground_truth_within_the_noise(bench, frames):
    _, b = bench
    for f in frames:
        # with the true hand-eye calibration only the tracker's ~0.1 mm marker noise remains
        T = optical_tracker.T_cam_femur_from_tracker(f["T_tracker_camMarker"], f["T_tracker_femurMarker"], b.T_camMarker_cam,
                                             b.T_femurMarker_femur)
        c = b.knee.femur_frame.distal_centre
        err = np.linalg.norm((T[:3, :3] - f["T_cam_femur"][:3, :3]) @ c + T[:3, 3] - f["T_cam_femur"][:3, 3])
        assert err < 6.0  # ~1.8 mm RMS (rotation noise of the markers over ~0.5 m lever arms)
        # with the calibrated (erroneous) hand-eye transform the error grows by the calibration error
        Tc = optical_tracker.T_cam_femur_from_tracker(f["T_tracker_camMarker"], f["T_tracker_femurMarker"],
                                              b.T_camMarker_cam_calibrated, b.T_femurMarker_femur)
        assert not np.allclose(Tc, T)


def test_tracker_chain_is_exact_without_noise(bench):
    cfg, _ = bench
    cfg = load_config(CFG, ["tracker.fiducial_noise_mm=0.0", "tracker.probe_points=200", "camera.noise=False"])
    b = capture.make_bench(cfg, 0)
    T_world_cam = se3_np.look_at(np.array([0.0, 0.0, 500.0]), np.zeros(3), np.array([1.0, 0, 0]))
    T_tc, T_tf = capture._measure_markers(b, T_world_cam, np.eye(4), np.random.default_rng(0))
    T = optical_tracker.T_cam_femur_from_tracker(T_tc, T_tf, b.T_camMarker_cam, b.T_femurMarker_femur)
    np.testing.assert_allclose(T, np.linalg.inv(T_world_cam), atol=1e-9)


@pytest.mark.slow
def test_simulate_command_writes_frames_previews_and_results(tmp_path):
    out = tmp_path / "sim"
    rc = cli.main(["simulate", "--config", CFG, "--out", str(out), "--config.static.n_poses=1",
                   "--config.static.frames_per_pose=2", "--config.workers=1", "--config.tracker.probe_points=200"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["n_frames"] == 2 and res["seconds_per_frame"] > 0
    f = load_frame(out / "frames" / "000001.npz")
    assert f["rgb"].shape == (360, 640, 3) and f["valid"].mean() > 0.2
    assert (out / "previews" / "000001_labels.png").is_file()
    assert json.loads((out / "config.json").read_text())["static"]["frames_per_pose"] == 2


def test_hand_held_protocol_moves_the_leg_about_a_fixed_hip(bench):
    cfg, b = bench
    cfg = load_config(CFG, ["protocol=hand_held", "hand_held.duration_s=2.0", "hand_held.tracker_time_offset_s=0.1"])
    specs = protocol_frames(b, cfg)
    assert len(specs) == 60
    head = b.knee.femur_frame.head_centre
    distal = b.knee.femur_frame.distal_centre
    T_cam_world = np.linalg.inv(specs[0]["T_world_cam"])
    heads = np.array([(T_cam_world @ s["T_world_femur"])[:3, :3] @ head + (T_cam_world @ s["T_world_femur"])[:3, 3] for s in specs])
    knees = np.array([s["T_world_femur"][:3, :3] @ distal + s["T_world_femur"][:3, 3] for s in specs])
    assert np.abs(heads - heads[0]).max() < 1e-6  # ball joint: the hip stays put in the camera
    assert np.linalg.norm(knees - knees[0], axis=1).max() > 5.0  # while the knee moves
    # the tracker samples the femur 0.1 s later than the camera
    assert not np.allclose(specs[10]["T_world_femur_tracker"], specs[10]["T_world_femur"])
    np.testing.assert_allclose(specs[10]["T_world_femur_tracker"], specs[13]["T_world_femur"], atol=1e-6)


def test_occlusion_band_from_candidates_equals_casting_every_pixel(bench):
    from mreg.geometry.camera import deproject_depth
    from mreg.sim.render import render_view, visible_from

    cfg, b = bench
    cam = b.cam
    rc = capture.raycaster_for(b, np.eye(4))
    spec = protocol_frames(b, cfg)[0]
    T_world_depth = spec["T_world_cam"] @ cam.T_colour_depth
    dv = render_view(rc, cam.K_depth, T_world_depth, cam.depth.width, cam.depth.height, fields=())
    fast = capture.occlusion_mask(rc, T_world_depth, dv["depth_mm"], cam)
    has = dv["depth_mm"] > 0
    p = deproject_depth(dv["depth_mm"], cam.K_depth)[has].astype(np.float64)
    p_w = p @ T_world_depth[:3, :3].T + T_world_depth[:3, 3]
    o_w = T_world_depth[:3, :3] @ cam.right_imager_origin_mm + T_world_depth[:3, 3]
    brute = np.zeros_like(fast)
    brute[has] = ~visible_from(rc, o_w, p_w, tol_mm=0.5)
    assert brute.sum() > 100  # there is a band to find
    assert not (fast & ~brute).any()  # never flags a visible point
    # it can miss points hidden only by an occluder thinner than a pixel (no depth sample on it)
    assert (brute & ~fast).sum() <= 0.01 * brute.sum()
    # and it casts far fewer pixels than the image holds (smooth surfaces get a small slack)
    cand = capture.occlusion_candidates(dv["depth_mm"], cam)
    assert cand.sum() < 3 * brute.sum() and cand.mean() < 0.15


def test_noise_off_point_map_is_the_colour_cameras_own_hits(bench):
    """With noise off every valid pixel's point is exactly its colour-camera hit, z (xn, yn, 1)."""
    from mreg.sim.render import camera_grid, render_view

    cfg, b = bench
    cam = b.cam
    rc = capture.raycaster_for(b, np.eye(4))
    spec = protocol_frames(b, cfg)[0]
    f = capture.capture_frame(b, spec["T_world_cam"], np.eye(4), rng=np.random.default_rng(0), raycaster=rc)
    cv = render_view(rc, cam.K_colour, spec["T_world_cam"], cam.colour.width, cam.colour.height, fields=(),
                     adaptive=b.adaptive_cast)
    xn, yn = camera_grid(cam.K_colour, cam.colour.width, cam.colour.height)
    z = cv["depth_mm"]
    expected = np.stack([xn[None, :] * z, yn[:, None] * z, z], -1)
    v = f["valid"]
    assert v.mean() > 0.2 and not (v & ~cv["hit"]).any()
    np.testing.assert_array_equal(f["xyz"][v], expected[v])
    assert not f["xyz"][~v].any()


@pytest.fixture(scope="module")
def femur_r_bench():
    """The bench on FemurR.stl as in its file: the figures below were measured on its triangles (on a drawn,
    deformed femur a few more pixels miss, 2.2e-4, and float32 depths and normals differ a little more)."""
    cfg = load_config(CFG, ["camera.noise=False", "static.n_poses=2", "static.frames_per_pose=1", "tracker.probe_points=300",
                            "anatomy.population=('FemurR.stl',)", "anatomy.shape.enabled=False"])
    return cfg, capture.make_bench(cfg, 0)


def test_adaptive_cast_matches_casting_every_pixel(femur_r_bench):
    """The simulator's adaptive cast against one ray per pixel, both views of the D415 at 640x360."""
    from mreg.sim.render import render_view

    cfg, b = femur_r_bench
    cam = b.cam
    rc = capture.raycaster_for(b, np.eye(4))
    fields = ("label", "normal_cam", "normal_scene", "geometry_id", "primitive_id")
    n_cast, n_pix = [], 0
    orig = rc._cast_raw
    rc._cast_raw = lambda rays, nthreads=0: (n_cast.append(len(rays)), orig(rays, nthreads))[1]
    for spec in protocol_frames(b, cfg):
        for K, T in ((cam.K_depth, spec["T_world_cam"] @ cam.T_colour_depth), (cam.K_colour, spec["T_world_cam"])):
            ex = render_view(rc, K, T, cam.colour.width, cam.colour.height, fields=fields)
            n_cast.clear()
            ad = render_view(rc, K, T, cam.colour.width, cam.colour.height, fields=fields, adaptive=True)
            assert sum(n_cast) < 0.6 * ex["hit"].size  # far fewer rays (32-38 % at 640x360, 22-26 % at 1280x720)
            same = (ex["geometry_id"] == ad["geometry_id"]) & (ex["primitive_id"] == ad["primitive_id"])
            # what it misses: geometry narrower than two pixels between samples (a few pixels in 10^5)
            assert (~same).mean() < 2e-4, (~same).sum()
            np.testing.assert_array_equal(ex["label"][same], ad["label"][same])
            h = same & ex["hit"]
            # filled pixels: the hit triangle's plane at the pixel's ray (1/z interpolated), to float32 rounding
            # (which grows with the depth: up to 4.7e-6 of it on grazing triangles at 0.5-1.1 m)
            np.testing.assert_allclose(ad["depth_mm"][h], ex["depth_mm"][h], rtol=6e-6, atol=1e-3)  # mm
            # normals from the scene's triangle table (float64 cross products) against Embree's float32 ones
            np.testing.assert_allclose(ad["normal_cam"][h], ex["normal_cam"][h], atol=1e-4)
            np.testing.assert_allclose(ad["normal_scene"][h], ex["normal_scene"][h], atol=1e-4)
            n_pix += ex["hit"].size
    assert n_pix > 0


def test_capture_frame_is_deterministic_with_its_colour_worker_thread():
    cfg = load_config(CFG, ["tracker.probe_points=200"])
    b = capture.make_bench(cfg, 0)
    spec = protocol_frames(b, load_config(CFG, ["static.n_poses=1", "static.frames_per_pose=1"]))[0]
    rc = capture.raycaster_for(b, np.eye(4))
    a, c = (capture.capture_frame(b, spec["T_world_cam"], np.eye(4), rng=np.random.default_rng(3), raycaster=rc, shade_seed=3)
            for _ in range(2))
    for k in ("rgb", "xyz", "valid", "label", "T_tracker_camMarker"):
        np.testing.assert_array_equal(a[k], c[k], err_msg=k)
    assert 0.2 < a["valid"].mean() < 0.95


@pytest.mark.slow
def test_colour_process_gives_the_same_frame_as_the_colour_thread():
    """camera.colour_worker='process' renders + shades the colour camera in a child: identical frames."""
    import dataclasses

    cfg = load_config(CFG, ["tracker.probe_points=200", "camera.colour_worker=process"])
    bp = capture.make_bench(cfg, 0)
    assert bp.colour_worker == "process"
    bt = dataclasses.replace(bp, colour_worker="thread")
    spec = protocol_frames(bp, load_config(CFG, ["static.n_poses=1", "static.frames_per_pose=1"]))[0]
    T_world_femur = np.eye(4)
    T_world_femur[:3, 3] = [3.0, -2.0, 1.0]  # a posed scene: the child must pose its copy the same way
    rc = capture.raycaster_for(bp, T_world_femur)
    fp, ft = (capture.capture_frame(b, spec["T_world_cam"], T_world_femur, rng=np.random.default_rng(5), raycaster=rc,
                                    shade_seed=5) for b in (bp, bt))
    for k in ft:
        np.testing.assert_array_equal(np.asarray(fp[k]), np.asarray(ft[k]), err_msg=k)
    cp = capture._colour_process(bp)
    cp.close()
    with pytest.raises(Exception, match="not running"):
        cp.submit(np.eye(4), bp.cam.K_colour, spec["T_world_cam"], 0, True)
    capture._COLOUR_PROCESSES.pop(bp, None)


def test_bad_camera_worker_and_cast_settings_are_refused():
    for key in ("camera.colour_worker=fork", "camera.cast=fast"):
        with pytest.raises(ValueError, match=key.split("=")[0]):
            capture.make_bench(load_config(CFG, [key, "tracker.probe_points=100"]), 0)


@pytest.mark.slow
def test_capture_burst_first_frame_is_capture_frame_and_its_noise_is_fresh_per_frame():
    """A still burst: one render, each frame its own D415 noise (independent: the mean of k has 1/sqrt(k) of it)."""
    import cv2
    import dataclasses

    cfg = load_config(CFG, ["tracker.probe_points=200"])
    b = capture.make_bench(cfg, 0)
    spec = protocol_frames(b, load_config(CFG, ["static.n_poses=1", "static.frames_per_pose=1"]))[0]
    rc = capture.raycaster_for(b, np.eye(4))
    one = capture.capture_frame(b, spec["T_world_cam"], np.eye(4), rng=np.random.default_rng(7), raycaster=rc, shade_seed=2,
                                timestamp_s=1.0)
    k = 8
    burst = capture.capture_burst(b, spec["T_world_cam"], np.eye(4), k, rng=np.random.default_rng(7), raycaster=rc,
                                  shade_seed=2, timestamp_s=1.0, frame_interval_s=0.05)
    assert len(burst) == k
    for key in one:
        np.testing.assert_array_equal(np.asarray(burst[0][key]), np.asarray(one[key]), err_msg=key)
    np.testing.assert_allclose([f["timestamp_s"] for f in burst], 1.0 + 0.05 * np.arange(k))
    for f in burst[1:]:  # the same scene and image, a new measurement and new tracker readings
        np.testing.assert_array_equal(f["rgb"], one["rgb"])
        np.testing.assert_array_equal(f["label"], one["label"])
        assert not np.array_equal(f["T_tracker_femurMarker"], one["T_tracker_femurMarker"])
    clean = dataclasses.replace(b, noise_cfg=b.noise_cfg.copy_and_resolve_references())
    clean.noise_cfg.enabled = False
    exact = capture.capture_frame(clean, spec["T_world_cam"], np.eye(4), rng=np.random.default_rng(7), raycaster=rc)
    # within the D415's working range (the operating room behind the wound is 2-4 m away, where edges dominate)
    every = np.all([f["valid"] for f in burst], 0) & exact["valid"] & (exact["xyz"][..., 2] < 1200.0)
    assert every.mean() > 0.2

    def fine(z):  # the error minus its 15 px local mean: the random part (the device's bias field is smooth)
        e = np.where(every, z - exact["xyz"][..., 2], 0).astype(np.float32)
        w = cv2.boxFilter(every.astype(np.float32), -1, (15, 15))
        return (e - cv2.boxFilter(e, -1, (15, 15)) / np.maximum(w, 1e-6))[every & (w > 0.99)]

    single = np.std(fine(burst[1]["xyz"][..., 2]))
    mean = np.std(fine(np.mean([f["xyz"][..., 2] for f in burst], 0)))
    assert single > 0.1  # mm: there is noise to average
    assert 0.25 < mean / single < 0.45, (mean, single)  # 1 / sqrt(8) = 0.354 for independent frames (measured 0.355)
    with pytest.raises(ValueError, match="n_frames"):
        capture.capture_burst(b, spec["T_world_cam"], np.eye(4), 0, rng=np.random.default_rng(0), raycaster=rc)
