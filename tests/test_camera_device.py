"""The D415 device population (mreg/sim/d415_device.py) and its place in the capture."""

import dataclasses
import types

import numpy as np
import pytest

from mreg.config import load_config
from mreg.io.frames import LABELS
from mreg.io.mesh import Mesh
from mreg.sim import capture, d415, d415_device, d415_noise, scene_parts
from mreg.sim.defaults import sim_config
from mreg.sim.render import SceneRaycaster, render_view
from mreg.sim.scene_parts import SceneMesh

CAM = d415.d415()
H, W = CAM.depth.height, CAM.depth.width
CFG = "mreg/configs/simulate.py"


def _unit(**kw):
    u = d415_device.draw_unit(sim_config().camera.device, 0, 0, d415_noise.default_noise_config(), scene_parts.MATERIALS)
    return dataclasses.replace(u, **kw)


def _null_unit(**kw):
    """A unit with every effect off (no bias, no drift, no subsurface, dry, no fattening, true extrinsics)."""
    base = dict(bias_rms_mm=0.0, drift_rms_mm=0.0, subsurface_mm=(0.0,) * len(scene_parts.MATERIALS), wetness=0.0,
                edge_fattening_px=0, extrinsic_rotvec_err_rad=(0.0, 0.0, 0.0), extrinsic_trans_err_mm=(0.0, 0.0, 0.0))
    base.update(kw)
    return _unit(**base)


def _exact_noise(**kw):
    """Noise on (so the unit acts) but no random part: no disparity noise, dropout, flying pixels, quantisation."""
    return d415_noise.resolve_noise_config(dict(dict(subpixel_rms_px=0.0, bias_rms_mm=0.0, quantise=False, dropout_rate=0.0,
                                            edge_flying_prob=0.0, edge_invalid_prob=0.0), **kw))


def _plane_depth(z_mm):
    return np.full((H, W), np.float32(z_mm)), np.broadcast_to(np.float32([0, 0, -1]), (H, W, 3)).copy()


def _units(cfg_device, seed, sessions):
    return [d415_device.draw_unit(cfg_device, seed, s, d415_noise.default_noise_config(), scene_parts.MATERIALS) for s in sessions]


# --------------------------------------------------------------------------- the draw


def test_sessions_draw_different_units_and_a_session_repeats():
    dev = sim_config().camera.device
    a = _units(dev, 0, range(20))
    assert _units(dev, 0, range(20)) == a  # same seed and session: the same unit
    assert len({u.unit_id for u in a}) == 20
    rms = np.array([d415_device.bias_rms_mm_at(u) for u in a])
    assert rms.min() >= 0.5 and rms.max() <= 2.0 and np.ptp(rms) > 0.7
    assert all(1 <= u.edge_fattening_px <= 3 for u in a)
    assert {u.edge_fattening_px for u in a} == {1, 2, 3}
    for u in a:
        assert 0.1 <= np.degrees(np.linalg.norm(u.extrinsic_rotvec_err_rad)) <= 0.3
        assert 0.5 <= np.linalg.norm(u.extrinsic_trans_err_mm) <= 1.0
        sub = dict(zip(scene_parts.MATERIALS, u.subsurface_mm))
        assert sub["metal"] == 0 and sub["bone"] <= 0.15 and all(0.3 <= sub[m] <= 1.5 for m in ("skin", "fat", "cartilage", "muscle"))
    assert _units(dev, 1, [0]) != a[:1]  # another seed, another unit


def test_a_pool_of_units_is_revisited_and_off_gives_no_unit():
    dev = sim_config().camera.device
    dev.units = 3
    pool = _units(dev, 0, range(20))
    assert len({u.unit_id for u in pool}) == 3
    same = [u for u in pool if u.unit_id == pool[0].unit_id]
    assert len(same) > 1 and all(dataclasses.replace(u, wetness=0.0) == dataclasses.replace(same[0], wetness=0.0)
                                 for u in same)
    dev.population = False
    assert _units(dev, 0, [0]) == [None]


def test_bad_device_config_raises_clear_errors():
    dev = sim_config().camera.device
    dev.units = -1
    with pytest.raises(d415_device.DeviceError, match="units"):
        _units(dev, 0, [0])
    dev = sim_config().camera.device
    dev.bias_rms_mm = (2.0, 0.5)
    with pytest.raises(d415_device.DeviceError, match="bias_rms_mm"):
        _units(dev, 0, [0])
    with pytest.raises(d415_device.DeviceError, match="unknown materials"):
        d415_device.subsurface_table({"skni": 1.0}, scene_parts.MATERIALS)


# --------------------------------------------------------------------------- bias field


def test_bias_field_rms_at_500_mm_matches_the_drawn_value_and_grows_as_z_squared():
    for s in range(4):
        u = _units(sim_config().camera.device, 0, [s])[0]
        f = d415_device.bias_field_mm(u, CAM.depth)
        assert abs(np.sqrt(np.mean(f.astype(np.float64) ** 2)) - u.bias_rms_mm) < 1e-4 * u.bias_rms_mm
        assert abs(f.mean()) < 1e-4
        # measured through the capture (flat plane, no random part); the disparity offset is linear in
        # depth to first order, z b / z_ref^2 <= 1 % at 500 mm and ~3 % at 1000 mm
        for z, rtol in ((500.0, 0.02), (1000.0, 0.06)):
            depth, normals = _plane_depth(z)
            meas, valid = d415.capture_depth(depth, normals, None, CAM, None, np.random.default_rng(0), _exact_noise(),
                                          unit=u)
            err = (meas - z)[valid].astype(np.float64)
            assert valid.mean() > 0.85
            np.testing.assert_allclose(np.sqrt(np.mean(err ** 2)), d415_device.bias_rms_mm_at(u, z), rtol=rtol)


def test_drift_is_zero_at_start_and_slow():
    u = _unit(drift_rms_mm=0.2, drift_period_s=600.0)
    f0 = d415_device.bias_field_mm(u, CAM.depth, 0.0)
    np.testing.assert_array_equal(f0, d415_device.bias_field_mm(u, CAM.depth))

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))

    assert rms(d415_device.bias_field_mm(u, CAM.depth, 1.0) - f0) < 0.005  # mm after one second
    assert 0.15 < rms(d415_device.bias_field_mm(u, CAM.depth, 300.0) - f0) < 0.6  # half a period: up to 2 x 0.2 mm


def test_ring_component_is_radially_symmetric_about_the_principal_point():
    u = _unit(ring_wavelength=0.1, ring_phase_rad=0.7)
    rad = np.linspace(0, 250, 40)[:, None]
    ang = np.linspace(0, 2 * np.pi, 13)[None, :]
    ring = d415_device.ring_pattern(u, CAM.depth, CAM.depth.cx + rad * np.cos(ang), CAM.depth.cy + rad * np.sin(ang))
    np.testing.assert_allclose(ring, np.broadcast_to(ring[:, :1], ring.shape), atol=1e-12)
    assert np.ptp(ring[:, 0]) > 1.9  # it does oscillate with the radius
    f = d415_device.ring_field(u, CAM.depth)  # on the pixel grid: the pattern, zero mean and unit RMS
    v, uu = np.mgrid[0:H, 0:W]
    p = d415_device.ring_pattern(u, CAM.depth, uu, v)
    np.testing.assert_allclose(f, (p - p.mean()) / p.std(), atol=1e-9)
    # the full field holds the rings: it correlates with Ring(r) as sqrt(ring_fraction)
    g = d415_device.bias_field_mm(_unit(ring_fraction=0.5), CAM.depth)
    ring_u = d415_device.ring_field(_unit(ring_fraction=0.5), CAM.depth)
    corr = np.mean(g * ring_u) / np.sqrt(np.mean(g.astype(np.float64) ** 2))
    assert 0.55 < corr < 0.85


# --------------------------------------------------------------------------- surface effects


def test_subsurface_bias_reads_deeper_by_material_along_the_ray():
    skin, metal = scene_parts.MATERIAL_IDS["skin"], scene_parts.MATERIAL_IDS["metal"]
    sub = tuple(1.0 if m == "skin" else 0.0 for m in scene_parts.MATERIALS)
    u = _null_unit(subsurface_mm=sub)
    depth, normals = _plane_depth(500.0)
    mat = np.full((H, W), skin, np.int16)
    mat[:, : W // 2] = metal
    meas, valid = d415.capture_depth(depth, normals, mat, CAM, None, np.random.default_rng(0), _exact_noise(), unit=u)
    v, uu = int(round(CAM.depth.cy)), int(round(CAM.depth.cx)) + 40
    assert abs(meas[v, uu] - 500.0 - 1.0 / np.sqrt(1 + ((uu - CAM.depth.cx) / CAM.depth.fx) ** 2
                                                     + ((v - CAM.depth.cy) / CAM.depth.fy) ** 2)) < 1e-3
    assert np.all(meas[valid & (mat == metal)] == 500.0)
    on_skin = meas[valid & (mat == skin)]  # 1 mm along the ray: z / |p| >= 0.78 at the corners
    assert on_skin.size and np.all((on_skin > 500.75) & (on_skin <= 501.0 + 1e-4))


def test_edge_fattening_moves_the_discontinuity_outward_by_the_configured_px():
    depth = np.full((H, W), np.float32(600.0))
    depth[:, :300] = 400.0  # near surface left of column 300
    depth[:50] = 0.0  # no depth: never spilled over
    for r in (1, 2, 3):
        out, spill = d415_device.fatten_edges(depth, r, 10.0, 0.02)
        row = out[100]
        assert np.all(row[:300 + r] == 400.0) and np.all(row[300 + r:] == 600.0)
        assert spill.sum() == r * (H - 50) and np.all(out[:50] == 0)
        _, normals = _plane_depth(1.0)
        meas, valid = d415.capture_depth(depth, normals, None, CAM, None, np.random.default_rng(0), _exact_noise(),
                                      unit=_null_unit(edge_fattening_px=r))
        assert np.all(meas[100, 300:300 + r] == 400.0) and meas[100, 300 + r] == 600.0
    out, spill = d415_device.fatten_edges(depth, 0, 10.0, 0.02)
    np.testing.assert_array_equal(out, depth)


def test_wet_holes_are_coherent_blobs_on_wet_tissue_only():
    import cv2

    # a cartilage sphere (radius 60 mm) at 450 mm facing the camera
    v, uu = np.mgrid[0:H, 0:W]
    x, y = (uu - CAM.depth.cx) / CAM.depth.fx, (v - CAM.depth.cy) / CAM.depth.fy
    d2 = 1 + x * x + y * y
    b = -2 * 450.0 / np.sqrt(d2)  # ray p = t (x, y, 1)/|.|, |p - c|^2 = R^2
    disc = b * b - 4 * (450.0 ** 2 - 60.0 ** 2)
    hit = disc > 0
    t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / 2, 0)
    z = (t / np.sqrt(d2)).astype(np.float32)
    p = np.stack([x * z, y * z, z], -1)
    n = (p - [0, 0, 450.0]) / 60.0
    n[~hit] = 0
    spec = np.where(hit, np.float32(0.9), np.float32(0.0))
    holes = d415_device.wet_holes(z, n, spec, _null_unit(wetness=1.0), CAM, np.random.default_rng(0))
    assert holes.any() and not holes[~hit].any()
    count, lab, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8))
    assert count - 1 <= 3 and stats[1:, cv2.CC_STAT_AREA].max() > 200  # one (or a few) large blob(s), not speckle
    assert not d415_device.wet_holes(z, n, spec * 0, _null_unit(wetness=1.0), CAM, np.random.default_rng(0)).any()
    assert not d415_device.wet_holes(z, n, spec, _null_unit(wetness=0.0), CAM, np.random.default_rng(0)).any()


# --------------------------------------------------------------------------- extrinsics


def _step_scene():
    """A near plane (femur, z = 400 mm, x < 0) in front of a far plane (soft tissue, z = 600 mm), drape material."""
    def quad(x0, x1, z):
        V = np.array([[x0, -400, z], [x1, -400, z], [x1, 400, z], [x0, 400, z]], np.float64)
        return Mesh(V, np.array([[0, 1, 2], [0, 2, 3]], np.int32))

    return SceneRaycaster([SceneMesh(quad(-400, 0, 400.0), LABELS["femur"], "drape"),
                           SceneMesh(quad(-600, 600, 600.0), LABELS["soft_tissue"], "drape")])


@pytest.mark.parametrize("align", ["resample", "rs_align"])
def test_extrinsic_error_shifts_the_aligned_depth_edge_by_fx_dt_over_z(align):
    rc = _step_scene()
    dt = 3.0  # mm along x: the near edge moves by fx_colour * dt / z in the aligned depth
    unit = _null_unit(extrinsic_trans_err_mm=(dt, 0.0, 0.0))
    T_world_cam = np.eye(4)
    shifts = {}
    for name, u in (("true", _null_unit()), ("error", unit)):
        bench = types.SimpleNamespace(cam=CAM, adaptive_cast=False, noise_cfg=_exact_noise(), device=u, align=align)
        dv, depth_meas, valid_d = capture._depth_branch(bench, rc, T_world_cam, 0.0, np.random.default_rng(0),
                                                        occlusion_thread=False)
        cv = render_view(rc, CAM.K_colour, T_world_cam, CAM.colour.width, CAM.colour.height, fields=("label",))
        xyz, valid = capture._colour_point_map(bench, cv, dv, depth_meas, valid_d)
        rows = slice(100, 260)
        near = (valid & (xyz[..., 2] < 500))[rows]
        label_near = (cv["label"] == LABELS["femur"])[rows]
        # the near surface's right edge: last near column per row (depth) against the label's
        last = np.arange(CAM.colour.width)[None, :]
        shifts[name] = np.mean(np.max(np.where(near, last, -1), 1) - np.max(np.where(label_near, last, -1), 1))
        # the label stays the colour camera's truth
        np.testing.assert_array_equal(cv["label"], render_view(rc, CAM.K_colour, T_world_cam, CAM.colour.width,
                                                               CAM.colour.height, fields=("label",))["label"])
    expected = CAM.colour.fx * dt / 400.0
    assert abs(shifts["true"]) <= 1.0
    assert abs(shifts["error"] - shifts["true"] - expected) < 1.0, (shifts, expected)
    assert d415_device.edge_offset_px(CAM, unit, 400.0) == pytest.approx(expected, rel=1e-3)


# --------------------------------------------------------------------------- in the capture


@pytest.fixture(scope="module")
def benches():
    over = ["tracker.probe_points=200", "static.n_poses=1", "static.frames_per_pose=1"]
    on = capture.make_bench(load_config(CFG, over), 1)
    off = capture.make_bench(load_config(CFG, over + ["camera.device.population=False"]), 1)
    return on, off


def _frame(bench, rng_seed=3):
    from mreg.sim.run import protocol_frames

    cfg = load_config(CFG, ["static.n_poses=1", "static.frames_per_pose=1"])
    spec = protocol_frames(bench, cfg)[0]
    return capture.capture_frame(bench, spec["T_world_cam"], np.eye(4), rng=np.random.default_rng(rng_seed),
                                 timestamp_s=2.0)


@pytest.mark.slow
def test_population_off_is_the_bench_without_a_unit_and_the_unit_changes_depth_only(benches):
    on, off = benches
    assert off.device is None and on.device is not None
    for f in dataclasses.fields(capture.Bench):  # the device's draw leaves every other part of the bench alone
        if f.name == "knee_at":  # a partial of the session's knee assembly: the same function and arguments
            assert (on.knee_at.func, on.knee_at.args[1:], on.knee_at.keywords) == \
                (off.knee_at.func, off.knee_at.args[1:], off.knee_at.keywords)
        elif f.name not in ("device", "knee", "parts", "tracker_model", "camera_marker", "femur_marker", "noise_cfg"):
            np.testing.assert_array_equal(np.asarray(getattr(on, f.name)), np.asarray(getattr(off, f.name)), f.name)
    assert on.noise_cfg == off.noise_cfg
    a, b = _frame(off), _frame(dataclasses.replace(on, device=None))
    for key in a:
        np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
    c = _frame(on)
    for key in a:  # depth effects leave colour, labels and poses alone (the tracker draws follow the depth's)
        if key not in ("xyz", "valid", "T_tracker_camMarker", "T_tracker_femurMarker"):
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(c[key]), err_msg=key)
    both = a["valid"] & c["valid"] & (a["xyz"][..., 2] < 1200.0)  # the wound, not the room (the bias grows as z^2)
    dz = (c["xyz"][..., 2] - a["xyz"][..., 2])[both]
    assert 0.3 < np.median(np.abs(dz)) < 5.0  # mm: bias, subsurface, extrinsics (edges move by far more)
    np.testing.assert_array_equal(_frame(on)["xyz"], c["xyz"])  # the same session repeats


def test_moved_view_matches_a_render_of_the_moved_camera():
    import cv2

    from mreg.sim.parametric import parametric_femur

    from mreg.geometry.se3_np import look_at

    femur = parametric_femur()
    rc = SceneRaycaster([SceneMesh(femur, LABELS["femur"], "bone")])
    unit = _null_unit(extrinsic_rotvec_err_rad=tuple(np.radians([0.2, -0.15, 0.1])), extrinsic_trans_err_mm=(0.6, -0.5, 0.3))
    rep = d415_device.reported_cam(CAM, unit)
    T_view_moved = CAM.T_colour_depth @ rep.T_depth_colour
    lo, hi = femur.vertices.min(0), femur.vertices.max(0)
    target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.15 * (hi[2] - lo[2])])  # distal femur
    T_world_cam = look_at(target + [0.0, -400.0, 60.0], target, [0.0, 0.0, 1.0])
    view = render_view(rc, CAM.K_colour, T_world_cam, CAM.colour.width, CAM.colour.height, fields=())
    exact = render_view(rc, CAM.K_colour, T_world_cam @ T_view_moved, CAM.colour.width, CAM.colour.height, fields=())
    moved = d415_device.moved_view(view, CAM.K_colour, T_view_moved)
    assert exact["hit"].sum() > 5000
    inner = cv2.erode(exact["hit"].astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert np.all(moved["hit"][inner])
    err = np.abs(moved["depth_mm"] - exact["depth_mm"])[inner]
    # bilinear reads of a faceted mesh: ~0.01 mm; a self-occlusion edge inside the silhouette may pick the other surface
    assert np.percentile(err, 99) < 0.15 and np.median(err) < 0.01, np.percentile(err, [50, 99, 100])
    assert np.mean(moved["hit"] != exact["hit"]) < 0.01


def test_bad_wet_lobe_is_refused():
    dev = sim_config().camera.device
    dev.wet_threshold = 0.0
    with pytest.raises(d415_device.DeviceError, match="wet_threshold"):
        _units(dev, 0, [0])
