"""Motion effects of a frame of a moving scene: rolling shutter, exposure blur, depth-colour offset, the leg posed by groups."""

import dataclasses

import numpy as np
import pytest

from mreg.config import load_config
from mreg.io.frames import LABELS
from mreg.sim import capture, motion_effects
from mreg.io.mesh import Mesh
from mreg.sim.render import GroupedRaycaster, SceneRaycaster, render_view
from mreg.sim.run import protocol_frames
from mreg.sim.scene_parts import SceneMesh

CFG = "mreg/configs/simulate.py"


def _translation(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def bench():
    cfg = load_config(CFG, ["protocol=hand_held", "hand_held.duration_s=1.0", "camera.noise=False",
                            "tracker.probe_points=300", "camera.width=424", "camera.height=240"])
    return cfg, capture.make_bench(cfg, 0)


def _equal_records(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_still_or_effects_off_give_todays_frame(bench):
    cfg, b = bench
    spec = protocol_frames(b, cfg)[3]
    T_wc = spec["T_world_cam"]
    flex0 = b.knee.flexion_deg
    still = motion_effects.FrameMotion(lambda t: (T_wc, np.eye(4), flex0))
    today = capture.capture_frame(b, T_wc, np.eye(4), timestamp_s=0.1, rng=np.random.default_rng(4),
                                  raycaster=capture.raycaster_for(b, np.eye(4)), shade_seed=4)
    moving = capture.capture_frame(b, None, None, timestamp_s=0.1, rng=np.random.default_rng(4), motion=still, shade_seed=4)
    _equal_records(today, moving)
    # effects off, the whole scene moving with the femur at the session's flexion: today's frame at that instant
    T_wf = lambda t: _translation([40.0 * t, 0.0, 0.0])
    whole = motion_effects.FrameMotion(lambda t: (T_wc, T_wf(t), flex0), leg_only=False)
    b_off = dataclasses.replace(b, motion_effects=dataclasses.replace(b.motion_effects, enabled=False))
    today = capture.capture_frame(b, T_wc, T_wf(0.2), timestamp_s=0.2, rng=np.random.default_rng(5),
                                  raycaster=capture.raycaster_for(b, T_wf(0.2)), shade_seed=5)
    off = capture.capture_frame(b_off, None, None, timestamp_s=0.2, rng=np.random.default_rng(5), motion=whole, shade_seed=5)
    _equal_records(today, off)
    with pytest.raises(ValueError, match="pose"):
        capture.capture_frame(b, T_wc, np.eye(4), rng=np.random.default_rng(0), motion=still)


def _plane_rig():
    """A rig stand-in over a plane z = 500 mm (camera at the origin): label femur left of x = 0, tibia right of it."""
    def quad(x0, x1, label, name):
        V = np.array([[x0, -600, 500], [x1, -600, 500], [x1, 600, 500], [x0, 600, 500]], np.float64)
        return SceneMesh(Mesh(V, np.array([[0, 1, 2], [0, 2, 3]], np.int32)), label, "bone", name)

    grc = GroupedRaycaster([SceneRaycaster([quad(-900, 0, LABELS["femur"], "a"), quad(0, 900, LABELS["tibia"], "b")])])
    grc.group_names = ("leg",)
    grc.geometry_group = np.array([0, 0, -1])

    class Rig:
        @staticmethod
        def group_poses(T_world_femur, motion):
            return {"leg": np.asarray(T_world_femur, np.float64)}

        def posed(self, grc, T_world_femur, motion):
            return grc.posed_groups([np.asarray(T_world_femur, np.float64)])

    return Rig(), grc


def test_rolling_shutter_shifts_rows_as_the_analytic_readout():
    rig, grc = _plane_rig()
    f, W, H, v_mm_s, readout_s = 100.0, 160, 120, 1000.0, 0.03
    K = np.array([[f, 0, 79.5], [0, f, 59.5], [0, 0, 1]])
    motion = motion_effects.FrameMotion(lambda t: (np.eye(4), _translation([v_mm_s * t, 0.0, 0.0]), 30.0))
    times = lambda rows: motion_effects.row_times(0.0, readout_s, H, rows)
    view = motion_effects.render_rolling(rig, grc, motion, times, K, np.eye(4), W, H, ("label", "geometry_id"), H // 4, True)
    edge = np.argmax(view["label"] == LABELS["tibia"], axis=1)  # first column right of the edge, per row
    for r0, t in zip(view["band_edges"][:-1], view["band_times_s"]):
        u_edge = K[0, 2] + f * v_mm_s * t / 500.0
        assert edge[r0] == int(np.floor(u_edge)) + 1 or edge[r0] == pytest.approx(u_edge, abs=1.0)
    # top to bottom the edge moves by f v readout (H - 4) / H / z px (bands 4 rows tall)
    shift = edge[-1] - edge[0]
    assert shift == pytest.approx(f * v_mm_s * readout_s * (H - 4) / H / 500.0, abs=1.0)
    assert abs(shift) >= 5
    still = render_view(grc.posed_groups([np.eye(4)]), K, np.eye(4), W, H, fields=("label",), adaptive=True)
    assert len(set(np.argmax(still["label"] == LABELS["tibia"], axis=1))) == 1


def test_blur_of_a_still_scene_changes_nothing_and_a_smear_spreads_an_edge():
    rig, grc = _plane_rig()
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    still = motion_effects.FrameMotion(lambda t: (np.eye(4), np.eye(4), 30.0))
    view = motion_effects.render_rolling(rig, grc, still, lambda r: motion_effects.row_times(0.0, 0.03, 120, r), K, np.eye(4), 160, 120,
                              ("label", "geometry_id", "normal_cam"), 8, True)
    su, sv = motion_effects.smear_px(rig, grc, still, view, np.eye(4), 0.01)
    assert not su.any() and not sv.any()
    img = np.where(view["label"] == LABELS["tibia"], 200, 40).astype(np.uint8)[..., None].repeat(3, -1)
    assert motion_effects.blur_along(img, su, sv, 9) is img
    moving = motion_effects.FrameMotion(lambda t: (np.eye(4), _translation([1000.0 * t, 0.0, 0.0]), 30.0))
    view = motion_effects.render_rolling(rig, grc, moving, lambda r: np.zeros(len(r)), K, np.eye(4), 160, 120,
                              ("label", "geometry_id", "normal_cam"), 1, True)
    su, sv = motion_effects.smear_px(rig, grc, moving, view, np.eye(4), 0.01)
    np.testing.assert_allclose(su[view["hit"]], 100.0 * 1000.0 * 0.01 / 500.0, rtol=1e-6)  # f v e / z = 2 px
    np.testing.assert_allclose(sv, 0.0, atol=1e-9)
    out = motion_effects.blur_along(img, su, sv, 9)
    row = out[60, :, 0].astype(int)
    ramp = np.flatnonzero((row > 40) & (row < 200))
    assert 1 <= len(ramp) <= 3  # a 2 px smear: the step becomes a ramp about 2 px wide
    np.testing.assert_array_equal(out[:, :70], img[:, :70])


def test_depth_offset_moves_depth_by_speed_times_offset(bench):
    cfg, b = bench
    b = dataclasses.replace(b, colour=None)  # the fixed shader: its image does not depend on the caster's grouping
    spec = protocol_frames(b, cfg)[0]
    T_wc = spec["T_world_cam"]
    v_mm_s, offset_s = 47.0, 0.008
    away = T_wc[:3, 2] * v_mm_s  # along the optical axis, away from the camera
    motion = motion_effects.FrameMotion(lambda t: (T_wc, _translation(away * t), b.knee.flexion_deg), leg_only=False)
    me = motion_effects.MotionEffects(enabled=True, depth_colour_offset_s=offset_s, bands=1)
    b_off = dataclasses.replace(b, motion_effects=me)
    moved = capture.capture_frame(b_off, None, None, timestamp_s=0.5, rng=np.random.default_rng(0), motion=motion)
    still = capture.capture_frame(b, T_wc, _translation(away * 0.5), timestamp_s=0.5, rng=np.random.default_rng(0),
                                  raycaster=capture.raycaster_for(b, _translation(away * 0.5)))
    np.testing.assert_array_equal(moved["rgb"], still["rgb"])  # colour at the frame's time
    np.testing.assert_array_equal(moved["T_cam_femur"], still["T_cam_femur"])
    both = moved["valid"] & still["valid"] & (still["label"] == LABELS["femur"])
    assert both.sum() > 500
    dz = moved["xyz"][..., 2][both] - still["xyz"][..., 2][both]
    assert np.median(dz) == pytest.approx(v_mm_s * offset_s, abs=0.02)  # 0.38 mm


def test_world_fixed_table_stays_while_the_leg_moves_and_flexes(bench):
    cfg, b = bench
    specs = protocol_frames(b, cfg)
    motion = specs[0]["motion"]
    cam = b.cam
    views, flex = [], []
    for t in (0.0, 0.9):
        T_wc, T_wf, fl = motion.pose_at(t)
        rc = motion_effects.raycaster_at(b, motion, t)
        assert isinstance(rc, GroupedRaycaster)
        views.append((rc, render_view(rc, cam.K_colour, T_wc, cam.colour.width, cam.colour.height,
                                      fields=("geometry_id", "label"), adaptive=True)))
        flex.append(fl)
    assert flex[0] != flex[1]
    name = lambda rc, v: np.array(rc.geometry_name + ("",))[v["geometry_id"]]
    sheet = (name(*views[0]) == "drape_sheet") & (name(*views[1]) == "drape_sheet")
    assert sheet.sum() > 1000
    np.testing.assert_allclose(views[0][1]["depth_mm"][sheet], views[1][1]["depth_mm"][sheet], atol=1e-3)
    centroid = [np.argwhere(v["label"] == LABELS["femur"]).mean(0) for _, v in views]
    assert np.linalg.norm(centroid[1] - centroid[0]) > 5.0  # while the femur moved in the image


def test_hand_held_frames_are_deterministic_and_carry_the_frame_flexion(bench):
    cfg, b = bench
    from mreg.config import to_dict
    from mreg.sim.run import render_spec
    import json

    cfg_json = json.dumps(to_dict(cfg), sort_keys=True)
    spec = protocol_frames(b, cfg)[20]
    a = render_spec(cfg_json, 0, 20, spec, {})
    c = render_spec(cfg_json, 0, 20, spec, {})
    _equal_records(a, c)
    T_wc, T_wf, fl = spec["motion"].pose_at(spec["timestamp_s"])
    assert a["flexion_deg"] == fl
    np.testing.assert_allclose(a["T_cam_femur"], np.linalg.inv(T_wc) @ T_wf, atol=1e-9)
    T_femur_tibia = np.linalg.inv(a["T_cam_femur"]) @ a["T_cam_tibia"]
    assert not np.allclose(T_femur_tibia, b.knee.T_femur_bone["tibia"], atol=1e-3)  # the knee flexed


def test_motion_config_is_checked():
    from mreg.sim.defaults import sim_config

    block = sim_config().camera.motion
    me = motion_effects.motion_effects_config(block, 0, 0)
    lo, hi = block.depth_colour_offset_ms
    assert lo / 1e3 <= me.depth_colour_offset_s <= hi / 1e3
    assert me == motion_effects.motion_effects_config(block, 0, 0) and me != motion_effects.motion_effects_config(block, 0, 1)
    block.colour_readout_ms = -1.0
    with pytest.raises(motion_effects.MotionEffectsError, match="readout"):
        motion_effects.motion_effects_config(block, 0, 0)


def test_groups_at_one_pose_render_as_the_whole_scene(bench):
    cfg, b = bench
    spec = protocol_frames(b, cfg)[0]
    rig = motion_effects.leg_rig(b)
    grc = rig.raycaster(b.knee.flexion_deg)
    assert grc.group_names == ("leg", "world")
    assert sorted(p.name for p in grc.parts) == sorted(p.name for p in b.parts)
    T = spec["motion"].pose_at(0.0)[1]
    cam = b.cam
    for adaptive in (False, True):
        one = render_view(capture.raycaster_for(b, T), cam.K_colour, spec["T_world_cam"], cam.colour.width,
                          cam.colour.height, fields=("label", "material", "normal_cam"), adaptive=adaptive)
        two = render_view(grc.posed_groups([T, T]), cam.K_colour, spec["T_world_cam"], cam.colour.width,
                          cam.colour.height, fields=("label", "material", "normal_cam"), adaptive=adaptive)
        same = one["label"] == two["label"]
        assert same.mean() > 0.9999
        np.testing.assert_allclose(two["depth_mm"][same], one["depth_mm"][same], atol=1e-3)
        np.testing.assert_allclose(two["normal_cam"][same], one["normal_cam"][same], atol=1e-5)
    with pytest.raises(motion_effects.MotionEffectsError, match="outside"):
        rig.T_femur_bone(-5.0)


def test_grouped_shading_fields_are_each_members_own_in_the_scene_frame(bench):
    from mreg.sim.render import SHADING_FIELDS

    cfg, b = bench
    spec = protocol_frames(b, cfg)[0]
    grc = motion_effects.leg_rig(b).raycaster(b.knee.flexion_deg)
    T_leg = _translation([30.0, -20.0, 10.0])  # the leg moved away from the world-fixed parts' rest pose
    posed = grc.posed_groups([T_leg, np.eye(4)])
    world_only = grc.members[1].posed(np.eye(4))
    assert posed._T_member_scene[1] is not None  # the world parts' maps go through the move into the scene frame
    cam, fields = b.cam, ("label", "material", "normal_cam") + SHADING_FIELDS
    for T_wc in (spec["T_world_cam"], spec["T_world_cam"] @ _translation([0.0, 80.0, 0.0])):
        two = render_view(posed, cam.K_colour, T_wc, cam.colour.width, cam.colour.height, fields=fields)
        one = render_view(world_only, cam.K_colour, T_wc, cam.colour.width, cam.colour.height, fields=fields)
        same = one["hit"] & two["hit"] & (np.abs(one["depth_mm"] - two["depth_mm"]) < 1e-3)
        assert same.sum() > 1000  # world-fixed pixels the leg does not hide
        np.testing.assert_allclose(two["normal_smooth_cam"][same], one["normal_smooth_cam"][same], atol=1e-4)
        np.testing.assert_allclose(two["contact_mm"][same], one["contact_mm"][same], atol=1e-3)
        np.testing.assert_array_equal(two["contact_material"][same], one["contact_material"][same])
        # the scene frame is the leg's (the first member's): the world parts' maps are the moved ones checked above
        n = two["normal_smooth_cam"][two["hit"]]
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
        assert (np.einsum("ij,ij->i", n, two["normal_cam"][two["hit"]]) > 0).all()


@pytest.mark.slow
def test_hand_held_with_every_new_effect_off_is_todays_twin():
    import json

    from mreg.config import to_dict
    from mreg.sim.run import render_spec

    cfg = load_config(CFG, ["protocol=hand_held", "hand_held.duration_s=1.0", "tracker.probe_points=300",
                            "camera.width=424", "camera.height=240", "camera.motion.enabled=False",
                            "hand_held.leg_only=False", "hand_held.lift_deg=0.0", "hand_held.flexion_amplitude_deg=0.0"])
    b = capture.make_bench(cfg, 0)
    spec = protocol_frames(b, cfg)[7]
    np.testing.assert_array_equal(spec["motion"].pose_at(spec["timestamp_s"])[1], spec["T_world_femur"])
    new = render_spec(json.dumps(to_dict(cfg), sort_keys=True), 0, 7, spec, {})
    old = capture.capture_frame(b, spec["T_world_cam"], spec["T_world_femur"], timestamp_s=spec["timestamp_s"],
                                rng=np.random.default_rng([int(cfg.seed), 0, 7]),
                                raycaster=capture.raycaster_for(b, spec["T_world_femur"]),
                                T_world_femur_tracker=spec["T_world_femur_tracker"], shade_seed=7)
    old["camera_pose_id"], old["frame_in_pose"] = np.int64(0), np.int64(7)
    _equal_records(old, new)


def test_world_fixed_parts_keep_their_texture_while_the_leg_moves(bench):
    cfg, b = bench
    # the fixed shader (the session colour's auto exposure, drift and the leg's moving shadows change the sheet's
    # pixels between frames; the texture lookup both shaders share is what is tested)
    b = dataclasses.replace(b, colour=None)
    motion = protocol_frames(b, cfg)[0]["motion"]
    frames = [capture.capture_frame(b, None, None, timestamp_s=t, rng=np.random.default_rng(1), motion=motion,
                                    shade_seed=3) for t in (0.3, 0.9)]
    rig = motion_effects.leg_rig(b)
    names = []
    for t in (0.3, 0.9):
        rc = motion_effects.raycaster_at(b, motion, t)
        v = render_view(rc, b.cam.K_colour, motion.pose_at(t)[0], b.cam.colour.width, b.cam.colour.height,
                        fields=("geometry_id",), adaptive=True)
        names.append(np.array(rc.geometry_name + ("",))[v["geometry_id"]])
    sheet = (names[0] == "drape_sheet") & (names[1] == "drape_sheet")
    import cv2

    sheet = cv2.erode(sheet.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # away from the leg's edges
    assert sheet.sum() > 1000 and rig is motion_effects.leg_rig(b)
    same = np.all(frames[0]["rgb"] == frames[1]["rgb"], -1)[sheet]
    assert same.mean() > 0.99  # same shading draws (shade_seed), the sheet's texture in the world frame
