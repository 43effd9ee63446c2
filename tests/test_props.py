"""The wound's props (mreg/sim/props.py): placement, clearance from the femur, hand coverage, the
marker at the bench's mount, per-session draws, materials known to the shader and the D415 model."""

import numpy as np
import open3d as o3d
import pytest

from mreg.io.frames import LABELS
from mreg.sim import props
from mreg.sim.anatomy import assemble_knee
from mreg.sim.defaults import sim_config
from mreg.sim.scene import build_scene, scene_triangle_count
from mreg.sim.scene_parts import MATERIALS


def scene_cfg(**kw):
    c = sim_config().scene
    for k, v in kw.items():
        setattr(c, k, v)
    return c


@pytest.fixture(scope="module")
def knee():
    return assemble_knee(flexion_deg=40.0, side="right")


def cluttered(knee, session, exposure=0.7, **kw):
    return build_scene(knee, exposure=exposure, n_retractors=-1, seed=session, clutter=scene_cfg(**kw),
                       clutter_key=(0, session))


def prop_parts(knee, parts, exposure=0.7, session=0):
    tidy = {p.name for p in build_scene(knee, exposure=exposure, n_retractors=0, seed=session)}
    return [p for p in parts if p.name not in tidy and p.label != LABELS["femur"]]


def femur_scene(knee):
    f = knee.meshes["femur"]
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(f.vertices.astype(np.float32)), o3d.core.Tensor(f.triangles.astype(np.uint32)))
    return sc


def test_props_never_enter_the_femur(knee):
    sc = femur_scene(knee)
    for session, exposure in ((0, 0.3), (1, 0.7), (2, 1.0), (3, 0.5)):
        parts = cluttered(knee, session, exposure, n_retractors=-1, retractor_count_range=(4, 4), n_hands_max=2,
                          n_sponges_max=3, suction_prob=1.0)
        extra = prop_parts(knee, parts, exposure, session)
        assert len(extra) > 10
        assert not any(p.label == LABELS["femur"] for p in extra)
        for p in extra:
            occ = sc.compute_occupancy(o3d.core.Tensor(p.mesh.vertices.astype(np.float32))).numpy()
            assert occ.sum() == 0, (session, p.name)


def test_scene_with_clutter_stays_lean_and_has_every_kind_of_prop(knee):
    parts = cluttered(knee, 5, retractor_count_range=(4, 4), suction_prob=1.0, n_sponges_max=3)
    names = " ".join(p.name for p in parts)
    for key in ("retractor_3", "femur_marker_spheres", "meniscus_lateral", "meniscus_medial", "fat_pad",
                "patella_cartilage", "suction_tip", "suction_tube", "floor", "walls", "back_table"):
        assert key in names, key
    tidy = build_scene(knee, exposure=0.7, seed=5)
    assert scene_triangle_count(parts) - scene_triangle_count(tidy) < 15_000
    assert {p.material for p in parts} <= set(MATERIALS)


def test_marker_spheres_sit_at_the_benchs_mounted_fiducials(knee):
    from mreg.sim.capture import make_bench
    from mreg.sim.optical_tracker import default_femur_marker

    cfg = sim_config()
    cfg.tracker.probe_points = 50
    bench = make_bench(cfg, 0, flexion_deg=40.0)
    np.testing.assert_allclose(props.femur_marker_pose(bench.knee), bench.T_femurMarker_femur, atol=1e-9)
    spheres = next(p for p in bench.parts if p.name == "femur_marker_spheres")
    assert spheres.label == LABELS["instrument"] and spheres.material == "marker"
    T = np.linalg.inv(bench.T_femurMarker_femur)
    F = default_femur_marker().fiducials_mm @ T[:3, :3].T + T[:3, 3]
    centres = spheres.mesh.vertices.reshape(len(F), -1, 3).mean(1)
    np.testing.assert_allclose(centres, F, atol=1e-6)
    r = np.linalg.norm(spheres.mesh.vertices.reshape(len(F), -1, 3) - F[:, None], axis=-1)
    np.testing.assert_allclose(r, props.SPHERE_RADIUS_MM, atol=1e-6)
    # the pins end at the femur's surface, outside it
    pins = next(p for p in bench.parts if p.name == "femur_marker_pins").mesh.vertices
    d = femur_scene(bench.knee).compute_distance(o3d.core.Tensor(pins.astype(np.float32))).numpy()
    assert 0.0 < d.min() < 4.0 and femur_scene(bench.knee).compute_occupancy(o3d.core.Tensor(pins.astype(np.float32))).numpy().sum() == 0


def _render_cover(parts, wound, dist_mm=450.0):
    """Share of the wound opening's pixels whose first hit is a hand, from a camera on the wound's normal."""
    import cv2

    from mreg.geometry.camera import intrinsics_matrix, project
    from mreg.geometry.se3_np import look_at
    from mreg.sim.render import SceneRaycaster, render_view

    K = intrinsics_matrix(300.0, 300.0, 160.0, 120.0)
    up = wound.rim[0] - wound.centre
    T = look_at(wound.centre + dist_mm * wound.normal, wound.centre, up - (up @ wound.normal) * wound.normal)
    rc = SceneRaycaster(parts)
    r = render_view(rc, K, T, 320, 240, fields=("geometry_id",))
    rim_cam = (wound.rim - T[:3, 3]) @ T[:3, :3]
    uv = project(rim_cam, K)
    mask = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(mask, [np.round(uv * 16).astype(np.int32)], 1, shift=4)
    names = np.array([p.name for p in parts] + [""])
    hit = names[r["geometry_id"]]
    hand = np.char.startswith(hit.astype(str), "hand_")
    return float(hand[mask > 0].mean())


@pytest.mark.slow
def test_hands_cover_the_wound_within_the_configured_range(knee):
    covers = []
    for session in range(6):
        parts = cluttered(knee, session, n_hands_max=2, hand_cover_range=(0.15, 0.25), hand_hold_prob=0.0,
                          retractor_count_range=(0, 0))
        hands = [p.mesh for p in parts if p.name.startswith("hand_")]
        wound = props.wound_from_parts(parts)
        ortho = props.wound_coverage(wound, hands)
        seen = _render_cover(parts, wound)
        if not hands:
            assert ortho == 0.0 and seen == 0.0
            continue
        covers.append((ortho, seen))
        assert 0.1 <= ortho <= 0.3, (session, ortho)
        assert 0.05 <= seen <= 0.35, (session, seen)
    assert len(covers) >= 2
    # no hands: nothing covered; the default range keeps them at most 30 %
    for session in range(6):
        parts = cluttered(knee, session)
        hands = [p.mesh for p in parts if p.name.startswith("hand_")]
        assert props.wound_coverage(props.wound_from_parts(parts), hands) <= 0.32


def test_sessions_differ_and_a_session_repeats(knee):
    a, b, c = cluttered(knee, 7), cluttered(knee, 7), cluttered(knee, 8)
    assert [p.name for p in a] == [p.name for p in b]
    for p, q in zip(a, b):
        assert p.material == q.material
        np.testing.assert_array_equal(p.mesh.vertices, q.mesh.vertices)
    assert [p.name for p in a] != [p.name for p in c] or any(
        not np.array_equal(p.mesh.vertices, q.mesh.vertices) for p, q in zip(a, c) if p.name.startswith(("hand", "sponge", "floor")))
    # the draws come from the props' own stream: the scene's own seed leaves the props' choices alone
    d = build_scene(knee, exposure=0.7, n_retractors=-1, seed=99, clutter=scene_cfg(), clutter_key=(0, 7))
    assert [p.name for p in d if p.name.startswith(("retractor", "hand", "sponge", "suction"))] == \
        [p.name for p in a if p.name.startswith(("retractor", "hand", "sponge", "suction"))]


def test_the_room_leaves_no_void_around_the_table(knee):
    from mreg.geometry.camera import intrinsics_matrix
    from mreg.geometry.se3_np import look_at
    from mreg.sim.render import SceneRaycaster, render_view
    from mreg.sim.leg import leg_axes

    ax = leg_axes(knee)
    K = intrinsics_matrix(200.0, 200.0, 160.0, 90.0)
    target = np.asarray(knee.landmarks["distal_centre"])
    tidy = build_scene(knee, seed=1)
    room = cluttered(knee, 1)
    for direction in (ax.up, ax.up + 0.8 * ax.lateral, ax.up - 0.8 * ax.thigh_up):
        d = direction / np.linalg.norm(direction)
        T = look_at(target + 900.0 * d, target, ax.thigh_up)
        before = render_view(SceneRaycaster(tidy), K, T, 320, 180)
        after = render_view(SceneRaycaster(room), K, T, 320, 180)
        assert after["hit"].all()
        assert (~before["hit"]).any()
        far = after["depth_mm"][~before["hit"]]
        assert far.min() > 700.0
    assert {p.name for p in room if p.name in props.ROOM_PART_NAMES} == set(props.ROOM_PART_NAMES)


def test_drapes_take_several_colours_and_every_material_is_shaded():
    from mreg.sim import d415_noise, shading

    assert set(MATERIALS) <= set(shading._MAT)
    assert tuple(d415_noise.SPECULARITY_BY_MATERIAL) == tuple(MATERIALS)
    knee = assemble_knee(flexion_deg=20.0, side="right")
    seen = set()
    for session in range(8):
        parts = cluttered(knee, session, room=False, wound_contents=False, femur_marker=False, n_hands_max=0,
                          n_sponges_max=0, suction_prob=0.0, retractor_count_range=(0, 0))
        seen |= {p.material for p in parts if p.name.startswith("drape")}
    assert seen == {"drape", "drape_blue", "drape_green"}


def test_bad_clutter_settings_raise(knee):
    from mreg.sim.scene_parts import SceneError

    with pytest.raises(SceneError, match="retractor shapes"):
        cluttered(knee, 0, retractor_shapes=("hook",), retractor_count_range=(2, 2))
    with pytest.raises(SceneError, match="hand_cover_range"):
        cluttered(knee, 0, hand_cover_range=(0.5, 0.2), n_hands_max=2)
    with pytest.raises(SceneError, match="drape_materials"):
        cluttered(knee, 0, drape_materials=("pink",))
    with pytest.raises(SceneError, match="clutter=cfg.scene"):
        build_scene(knee, n_retractors=-1)


def test_the_everted_patellas_cartilage_and_the_plateau_show_in_the_wound():
    from mreg.geometry.camera import intrinsics_matrix
    from mreg.geometry.se3_np import look_at
    from mreg.sim.render import SceneRaycaster, render_view
    from mreg.sim.leg import leg_axes
    from mreg.sim.scene_parts import MATERIAL_IDS

    knee = assemble_knee(flexion_deg=60.0, side="right")
    K = intrinsics_matrix(600.0, 600.0, 320.0, 180.0)
    counts = []
    for session in (4, 5, 6):
        busy = build_scene(knee, exposure=0.9, n_retractors=-1, seed=session, clutter_key=(0, session),
                           clutter=scene_cfg(n_hands_max=0, n_sponges_max=0, suction_prob=0.0,
                                             retractor_count_range=(0, 0), patella_margin_mm=(20.0, 20.0)))
        tidy = build_scene(knee, exposure=0.9, n_retractors=0, seed=session)
        w = props.wound_from_parts(busy)
        T = look_at(w.centre + 380.0 * w.normal, w.centre, leg_axes(knee).thigh_up)
        row = []
        for parts in (busy, tidy):
            r = render_view(SceneRaycaster(parts), K, T, 640, 360, fields=("label", "material"))
            row += [int(((r["label"] == LABELS["patella"]) & (r["material"] == MATERIAL_IDS["cartilage"])).sum()),
                    int((r["label"] == LABELS["patella"]).sum()), int((r["label"] == LABELS["tibia"]).sum())]
        counts.append(row)
    counts = np.array(counts)  # busy: cartilage, patella, tibia; tidy: cartilage (none: one material), patella, tibia
    assert counts[:, 0].max() > 300 and counts[:, 0].min() > 50, counts
    assert np.all(counts[:, 1] > counts[:, 4]) and np.all(counts[:, 3] == 0), counts
    assert counts[:, 2].sum() > counts[:, 5].sum(), counts
