"""The femur shape space: identity at zero, measured scale factors, closed meshes stay closed, the
per-session draw (population minus held out, own random stream), provenance in frame records."""

import dataclasses

import numpy as np
import pytest

from mreg.io.mesh import to_open3d
from mreg.sim import anatomy
from mreg.sim import d415, femur_shape
from mreg.sim.femur_frame import femur_anatomical_frame
from mreg.sim.defaults import sim_config

needs_bones = pytest.mark.skipif(not anatomy._bones_present(None), reason="shared anatomy meshes not found")
BP3D = anatomy.anatomy_dir() / "femurs" / "bp3d_taro_femur_r.stl"
needs_bp3d = pytest.mark.skipif(not BP3D.is_file(), reason="BodyParts3D femur not found")


def _twin(path):
    mesh, _, _ = anatomy._twin_femur(str(path.resolve()), anatomy._dir_key(None), "")
    return mesh, femur_anatomical_frame(mesh, "right")


@pytest.fixture(scope="module")
def femur_r():
    return _twin(anatomy.anatomy_dir() / "FemurR.stl")


def _closed(mesh):
    o = to_open3d(mesh)
    return o.is_watertight() and o.is_edge_manifold() and o.is_vertex_manifold() and not o.is_self_intersecting()


@needs_bones
def test_zero_amplitude_is_the_identity(femur_r):
    mesh, ff = femur_r
    assert femur_shape.FemurShape().is_identity()
    assert femur_shape.FemurShape(warp_seed=7, warp_length_mm=30.0).is_identity()  # no amplitude: the seed does nothing
    assert femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape()) is mesh
    p = np.asarray(mesh.vertices)
    assert femur_shape.warp_map(p, 0.0, 60.0, 3) is p and femur_shape.varus_map(p, 0.0) is p and femur_shape.trochlea_map(p, 0.0, p[0]) is p
    # a tiny amplitude moves the vertices by about that much, not more
    tiny = femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape(warp_amplitude_mm=1e-6, warp_seed=3))
    assert 0 < np.abs(tiny.vertices - p).max() < 1e-5
    np.testing.assert_array_equal(tiny.triangles, mesh.triangles)


@needs_bones
def test_scale_factors_measured_on_the_result_match_the_drawn_ones(femur_r):
    mesh, ff = femur_r
    s = femur_shape.FemurShape(ml_scale=1.08, ap_scale=0.92, length_scale=1.05)
    fd = femur_anatomical_frame(femur_shape.deform_femur(mesh, ff, s), "right")
    assert fd.epicondylar_width_mm / ff.epicondylar_width_mm == pytest.approx(1.08, abs=0.005)
    assert fd.length_mm / ff.length_mm == pytest.approx(1.05, abs=0.005)
    assert fd.ap_depth_mm / ff.ap_depth_mm == pytest.approx(0.92, abs=0.02)  # the distal 35 mm band moves a little
    np.testing.assert_allclose(fd.distal_centre, ff.distal_centre, atol=0.5)  # scaled about the distal centre
    assert anatomy.mesh_volume_mm3(femur_shape.deform_femur(mesh, ff, s)) / anatomy.mesh_volume_mm3(mesh) == pytest.approx(1.08 * 0.92 * 1.05, rel=1e-9)


@needs_bones
@needs_bp3d
@pytest.mark.slow
@pytest.mark.parametrize("path", ["FemurR.stl", "femurs/bp3d_taro_femur_r.stl"])
def test_drawn_shapes_keep_a_closed_plausible_femur(path):
    mesh, ff = _twin(anatomy.anatomy_dir() / path)
    assert _closed(mesh)
    rng = np.random.default_rng(11)
    cfg = sim_config().anatomy.shape
    for _ in range(4):
        s = femur_shape.draw_femur_shape(cfg, rng)
        md = femur_shape.deform_femur(mesh, ff, s)
        assert _closed(md), s
        vol = anatomy.mesh_volume_mm3(md) / anatomy.mesh_volume_mm3(mesh) / (s.ml_scale * s.ap_scale * s.length_scale)
        assert abs(vol - 1.0) < 0.05, (vol, s)  # beyond the scale factors the volume changes by < 5 %
        fd = femur_anatomical_frame(md, "right")  # landmarks recomputed on the deformed bone
        assert abs(fd.epicondylar_width_mm / ff.epicondylar_width_mm / s.ml_scale - 1.0) < 0.05
        assert abs(fd.length_mm / ff.length_mm / s.length_scale - 1.0) < 0.02
        assert 18.0 < fd.head_radius_mm < 32.0


@needs_bones
def test_varus_turns_the_distal_end_medially_and_tilts_the_joint_line(femur_r):
    mesh, ff = femur_r
    R, o = ff.T_femur_anat[:3, :3], ff.T_femur_anat[:3, 3]

    def condyle_heights(m):
        p = (m.vertices - o) @ R  # anat: x lateral, z proximal
        return p[p[:, 0] < -10, 2].min(), p[p[:, 0] > 10, 2].min()  # distal-most medial, lateral

    med0, lat0 = condyle_heights(mesh)
    med, lat = condyle_heights(femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape(varus_deg=4.0)))
    # varus: the lateral condyle sinks against the medial one by about width x tan(4 deg)
    tilt = (lat - med) - (lat0 - med0)
    assert -0.07 * 1.2 * 50 < tilt < -0.07 * 0.5 * 50
    md = femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape(varus_deg=4.0))
    p0, p1 = (mesh.vertices - o) @ R, (md.vertices - o) @ R
    distal = p0[:, 2] < p0[:, 2].min() + 10
    assert (p1[distal, 0] - p0[distal, 0]).mean() < -1.0  # the distal end moved medially (-x)
    prox = p0[:, 2] > 150
    assert np.abs(p1[prox] - p0[prox]).max() < 1e-9  # the shaft above the blend stays put


@needs_bones
def test_osteophytes_and_trochlea_change_only_the_distal_femur(femur_r):
    mesh, ff = femur_r
    R, o = ff.T_femur_anat[:3, :3], ff.T_femur_anat[:3, 3]
    p0 = (mesh.vertices - o) @ R
    s = femur_shape.FemurShape(osteophytes=((0.0, 15.0, 3.0), (np.pi, 10.0, 2.0)))
    p1 = (femur_shape.deform_femur(mesh, ff, s).vertices - o) @ R
    moved = np.linalg.norm(p1 - p0, axis=1)
    assert moved.max() == pytest.approx(3.0, abs=0.3)  # a 3 mm bump
    assert moved[p0[:, 2] > p0[:, 2].min() + 60].max() < 1e-3
    # the lateral one (+x) bulges outwards at the periphery
    band = np.abs(p0[:, 2] - p0[:, 2].min() - 15.0) < 2.0
    assert p1[band, 0].max() > p0[band, 0].max() + 2.0
    assert anatomy.mesh_volume_mm3(femur_shape.deform_femur(mesh, ff, s)) > anatomy.mesh_volume_mm3(mesh)
    # a deeper trochlear groove: the groove's surface moves posteriorly, the posterior condyles do not
    t = (ff.landmarks["trochlea"] - o) @ R
    p2 = (femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape(trochlea_depth_mm=1.5)).vertices - o) @ R
    near = np.linalg.norm(p0 - t, axis=1) < 4.0
    assert -1.6 < (p2[near, 1] - p0[near, 1]).mean() < -0.8
    post = p0[:, 1] < -20
    assert np.abs(p2[post] - p0[post]).max() < 1e-3


@needs_bones
def test_a_fold_is_refused(femur_r):
    mesh, ff = femur_r
    with pytest.raises(femur_shape.FemurShapeError, match="fold"):
        femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape(warp_amplitude_mm=10.0, warp_length_mm=10.0))
    with pytest.raises(femur_shape.FemurShapeError, match="ml_scale"):
        femur_shape.deform_femur(mesh, ff, femur_shape.FemurShape(ml_scale=3.0))


def test_draw_respects_the_ranges_and_the_switch():
    cfg = sim_config().anatomy.shape
    rng = np.random.default_rng(0)
    shapes = [femur_shape.draw_femur_shape(cfg, rng) for _ in range(200)]
    for name, key in (("ml_scale", "ml_scale"), ("ap_scale", "ap_scale"), ("length_scale", "length_scale"),
                      ("varus_deg", "varus_valgus_deg"), ("trochlea_depth_mm", "trochlea_depth_mm"),
                      ("warp_amplitude_mm", "warp_amplitude_mm")):
        v = np.array([getattr(s, name) for s in shapes])
        lo, hi = cfg[key]
        assert v.min() >= lo and v.max() <= hi and v.max() - v.min() > 0.8 * (hi - lo), name
    n = np.array([len(s.osteophytes) for s in shapes])
    assert n.min() == cfg.osteophytes[0] and n.max() == cfg.osteophytes[1]
    angles = np.array([a for s in shapes for a, _, _ in s.osteophytes])
    # none in the posterior sector (-90 deg +- 45)
    assert np.all(np.abs(np.angle(np.exp(1j * (angles + np.pi / 2)))) >= np.deg2rad(45.0) - 1e-9)
    cfg.enabled = False
    assert femur_shape.draw_femur_shape(cfg, rng).is_identity()


def test_session_femur_draws_from_the_population_minus_held_out():
    a = sim_config().anatomy
    draws = [femur_shape.session_femur(a, 0, s) for s in range(40)]
    assert {d[0] for d in draws} == set(a.population)
    assert femur_shape.session_femur(a, 0, 3) == femur_shape.session_femur(a, 0, 3)  # deterministic per (seed, session)
    rng = np.random.default_rng([0, 3, femur_shape.FEMUR_STREAM])  # its own stream
    entry = a.population[int(rng.integers(len(a.population)))]
    assert femur_shape.session_femur(a, 0, 3) == (entry, femur_shape.draw_femur_shape(a.shape, rng))
    a.held_out = ("FemurR.stl",)
    assert {femur_shape.session_femur(a, 0, s)[0] for s in range(20)} == {"femurs/bp3d_taro_femur_r.stl"}
    a.held_out = tuple(a.population)
    with pytest.raises(femur_shape.FemurShapeError, match="leaves no femur"):
        femur_shape.session_femur(a, 0, 0)
    a.held_out = ("nope.stl",)
    with pytest.raises(femur_shape.FemurShapeError, match="not in anatomy.population"):
        femur_shape.session_femur(a, 0, 0)
    a.held_out, a.femur = (), "/some/femur.stl"
    assert femur_shape.session_femur(a, 0, 5) == ("/some/femur.stl", femur_shape.FemurShape())  # that femur, undeformed


@needs_bones
def test_shape_off_and_one_femur_give_the_default_knee():
    cfg = sim_config()
    cfg.anatomy.shape.enabled, cfg.anatomy.population = False, ("FemurR.stl",)
    k = anatomy.session_knee(cfg, 4)
    k0 = anatomy.assemble_knee(cfg.knee.flexion_deg, side=cfg.knee.side, patella=cfg.knee.patella)
    assert k.femur_source.bone_scale == 1.0 and k.femur_source.shape == {}
    for b in anatomy.KNEE_BONES:
        np.testing.assert_array_equal(k.T_femur_bone[b], k0.T_femur_bone[b])
        np.testing.assert_array_equal(k.meshes[b].vertices, k0.meshes[b].vertices)
    for n in anatomy.KNEE_LANDMARKS:
        np.testing.assert_array_equal(k.landmarks[n], k0.landmarks[n])
    np.testing.assert_array_equal(k.femur_source.T_femur_file, np.eye(4))


@needs_bones
@pytest.mark.slow
def test_a_drawn_knee_carries_its_provenance_into_frame_records(tmp_path):
    import hashlib

    from mreg.io.frames import load_frame, save_frame
    from mreg.sim import capture

    cfg = sim_config()
    k = anatomy.session_knee(cfg, 2)
    src = k.femur_source
    entry, shape = femur_shape.session_femur(cfg.anatomy, cfg.seed, 2)
    path = (anatomy.anatomy_dir() / entry).resolve()
    assert src.path == str(path) and src.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert src.shape == shape.as_dict() and src.instance.endswith(shape.short_id())
    assert src.instance.startswith(f"{path.stem}-{src.sha256[:8]}-s")
    # the tibia is scaled to the femur
    ref = anatomy._reference_frame(anatomy._dir_key(None)).epicondylar_width_mm
    assert src.bone_scale == pytest.approx(k.femur_frame.epicondylar_width_mm / ref)
    tib0 = anatomy.load_bone("tibia")
    assert np.ptp(k.meshes["tibia"].vertices[:, 2]) == pytest.approx(src.bone_scale * np.ptp(tib0.vertices[:, 2]))
    # frame record keys (a dummy image: only the record's assembly is under test here)
    bench = dataclasses.make_dataclass("B", ["cam", "knee", "session", "exposure"])(
        cam=d415.d415(424, 240), knee=k, session=2, exposure=0.5)
    H, W = 240, 424
    rec = capture._frame_record(bench, np.eye(4), np.eye(4), 0.0, np.zeros((H, W, 3), np.uint8),
                                np.zeros((H, W, 3), np.float32), np.zeros((H, W), bool), np.zeros((H, W), np.uint8),
                                np.eye(4), np.eye(4))
    save_frame(tmp_path / "f.npz", rec)
    back = load_frame(tmp_path / "f.npz")
    assert str(back["femur_mesh"]) == src.path and str(back["femur_sha256"]) == src.sha256
    assert str(back["femur_instance"]) == src.instance


@needs_bones
@pytest.mark.slow
def test_the_femur_draw_leaves_the_other_session_draws_alone():
    from mreg.sim import capture

    on = sim_config()
    on.tracker.probe_points = 100
    off = sim_config()
    off.tracker.probe_points = 100
    off.anatomy.shape.enabled, off.anatomy.population = False, ("FemurR.stl",)
    b_on, b_off = capture.make_bench(on, 1), capture.make_bench(off, 1)
    assert b_on.knee.femur_source.instance != b_off.knee.femur_source.instance
    # the hand-eye calibration error comes from the bench's own stream, untouched by the femur's
    np.testing.assert_array_equal(b_on.T_camMarker_cam_calibrated, b_off.T_camMarker_cam_calibrated)
    np.testing.assert_array_equal(b_on.T_camMarker_cam, b_off.T_camMarker_cam)
