"""Surgical scene: parts, labels, realistic envelope, incision size, occlusion by tissue, exposed points."""

import types

import numpy as np
import open3d as o3d
import pytest

from mreg.geometry.camera import intrinsics_matrix
from mreg.io.frames import LABELS
from mreg.sim.anatomy import assemble_knee
from mreg.geometry.se3_np import look_at
from mreg.sim.render import SceneRaycaster, render_view
from mreg.sim.leg import build_envelope, leg_axes
from mreg.sim.scene import build_scene, exposed_femur_points, scene_triangle_count
from mreg.sim.scene_parts import MATERIALS, SceneError


def make_knee(flexion_deg=20.0):
    return assemble_knee(flexion_deg=flexion_deg, side="right")




@pytest.fixture(scope="module")
def knee():
    return make_knee(20.0)


K320 = intrinsics_matrix(300.0, 300.0, 160.0, 90.0)


def label_counts(knee, parts, direction, dist=420.0):
    ax = leg_axes(knee)
    target = np.asarray(knee.landmarks["trochlea"])
    T = look_at(target + dist * direction, target, ax.thigh_up)
    r = render_view(SceneRaycaster(parts), K320, T, 320, 180)
    return np.bincount(r["label"].reshape(-1), minlength=6), r


def test_scene_parts_labels_materials_and_budget(knee):
    parts = build_scene(knee)
    assert scene_triangle_count(parts) < 150_000
    mats = {p.material for p in parts}
    assert {"bone", "cartilage", "skin", "fat", "muscle", "remnant", "metal", "drape", "table", "rig"} <= mats
    assert mats <= set(MATERIALS)
    by_label = {}
    for p in parts:
        by_label.setdefault(p.label, set()).add(p.material)
    assert by_label[LABELS["femur"]] == {"bone", "cartilage"}
    assert by_label[LABELS["instrument"]] == {"metal"}
    assert by_label[LABELS["soft_tissue"]] == {"skin", "fat", "muscle", "remnant"}
    assert by_label[LABELS["background"]] == {"drape", "table", "rig"}
    # The femur parts are the femur mesh itself (femur frame): its vertices, its triangles split
    # between bone and cartilage; the tibia parts are posed.
    femur = knee.meshes["femur"]
    femur_parts = [p for p in parts if p.label == LABELS["femur"]]
    for p in femur_parts:
        np.testing.assert_array_equal(p.mesh.vertices, femur.vertices)
    tri = np.concatenate([p.mesh.triangles for p in femur_parts])
    np.testing.assert_array_equal(tri[np.lexsort(tri.T[::-1])], femur.triangles[np.lexsort(femur.triangles.T[::-1])])
    assert all(np.all(np.isfinite(p.mesh.vertices)) for p in parts)


def test_envelope_radii_are_anatomical_and_cover_the_bones(knee):
    env = build_envelope(knee)
    ax = leg_axes(knee)
    r = env.radius.mean(1)

    def mean_r(lo, hi):
        return r[(env.s > lo) & (env.s < hi)].mean()

    assert 60 <= mean_r(150, ax.hip_s - 40) <= 90  # thigh
    assert 45 <= mean_r(-15, 15) <= 65  # knee
    assert 35 <= mean_r(ax.ankle_s + 60, -60) <= 55  # shin
    # No bone vertex outside the (uncut) envelope: every one is inside the closed skin.
    from mreg.sim.leg import envelope_mesh, posed_bone_meshes

    skin = envelope_mesh(env, None)
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(skin.vertices.astype(np.float32)), o3d.core.Tensor(skin.triangles.astype(np.uint32)))
    for name, m in posed_bone_meshes(knee).items():
        occ = sc.compute_occupancy(o3d.core.Tensor(m.vertices[::3].astype(np.float32))).numpy()
        assert occ.mean() > 0.995, name


def test_exposure_is_monotone_and_tissue_hides_the_femur_from_behind(knee):
    ax = leg_axes(knee)
    counts = [label_counts(knee, build_scene(knee, exposure=e, n_retractors=0), ax.up)[0][LABELS["femur"]]
              for e in (0.0, 0.5, 1.0)]
    assert counts[0] < counts[1] < counts[2], counts
    default, r = label_counts(knee, build_scene(knee), ax.up)
    assert default[LABELS["femur"]] > 200
    assert default[LABELS["soft_tissue"]] > default[LABELS["femur"]]
    assert default[LABELS["instrument"]] > 0
    behind, _ = label_counts(knee, build_scene(knee, exposure=1.0), -ax.up)
    assert behind[LABELS["femur"]] == 0 and behind[LABELS["tibia"]] == 0 and behind[LABELS["patella"]] == 0
    side, _ = label_counts(knee, build_scene(knee, exposure=0.0, n_retractors=0), ax.lateral)
    assert side[LABELS["femur"]] == 0


def test_shin_envelope_follows_the_tibia():
    for flex in (0.0, 70.0):
        k = make_knee(flex)
        env = build_envelope(k)
        ankle = np.asarray(k.landmarks["ankle_centre"])
        c, _, _ = env.frame_at(np.array([leg_axes(k).ankle_s]))
        assert np.linalg.norm(c[0] - ankle) < 25.0, flex


def test_scene_is_deterministic_for_a_seed(knee):
    a, b, c = build_scene(knee, seed=3), build_scene(knee, seed=3), build_scene(knee, seed=4)
    assert [p.name for p in a] == [p.name for p in b]
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p.mesh.vertices, q.mesh.vertices)
    skin = lambda parts: next(p for p in parts if p.name == "skin").mesh.vertices
    assert not np.array_equal(skin(a), skin(c))


def test_exposed_points_lie_on_the_exposed_femur(knee):
    pts = exposed_femur_points(knee, exposure=1.0, n=500, seed=1, n_views=12, rays_per_view=3000)
    assert pts.shape == (500, 3)
    sc = o3d.t.geometry.RaycastingScene()
    f = knee.meshes["femur"]
    sc.add_triangles(o3d.core.Tensor(f.vertices.astype(np.float32)), o3d.core.Tensor(f.triangles.astype(np.uint32)))
    assert sc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().max() < 0.05
    # Distal femur only, and on its anterior/distal side.
    ax = leg_axes(knee)
    h = (pts - ax.pivot) @ ax.thigh_up
    assert h.max() < 150.0
    small = exposed_femur_points(knee, exposure=0.2, n=5000, seed=1, n_views=12, rays_per_view=3000)
    assert len(small) < 5000


def test_bad_parameters_raise():
    k = make_knee(0.0)
    with pytest.raises(SceneError, match="exposure"):
        build_scene(k, exposure=1.5)
    with pytest.raises(SceneError, match="n_retractors"):
        build_scene(k, n_retractors=-1)
    with pytest.raises(SceneError, match="landmark"):
        build_scene(types.SimpleNamespace(meshes=k.meshes, T_femur_bone=k.T_femur_bone, landmarks={}))


def test_clutter_off_gives_the_tidy_scene_bit_for_bit(knee):
    from mreg.sim.defaults import sim_config

    off = sim_config().scene
    off.clutter, off.n_retractors = False, 2
    for seed, exposure in ((3, 0.7), (11, 0.4)):
        a = build_scene(knee, exposure=exposure, seed=seed)
        b = build_scene(knee, exposure=exposure, n_retractors=int(off.n_retractors), seed=seed, clutter=off,
                        clutter_key=(0, seed))
        assert [(p.name, p.label, p.material) for p in a] == [(p.name, p.label, p.material) for p in b]
        for p, q in zip(a, b):
            np.testing.assert_array_equal(p.mesh.vertices, q.mesh.vertices)
            np.testing.assert_array_equal(p.mesh.triangles, q.mesh.triangles)
    # the old materials keep their ids
    assert MATERIALS[:10] == ("bone", "cartilage", "skin", "fat", "muscle", "remnant", "metal", "drape", "table", "rig")


def test_clutter_leaves_the_leg_and_the_wound_walls_alone(knee):
    from mreg.sim.defaults import sim_config

    on = sim_config().scene
    tidy = {p.name: p for p in build_scene(knee, exposure=0.7, seed=3)}
    busy = {p.name: p for p in build_scene(knee, exposure=0.7, n_retractors=-1, seed=3, clutter=on, clutter_key=(0, 3))}
    for name in ("femur_bone", "femur_cartilage", "tibia_bone", "fibula"):
        np.testing.assert_array_equal(tidy[name].mesh.vertices, busy[name].mesh.vertices)
    assert "patella" in tidy and "patella_cartilage" in busy and "patella_bone" in busy
    n_pat = len(tidy["patella"].mesh.triangles)
    assert len(busy["patella_bone"].mesh.triangles) + len(busy["patella_cartilage"].mesh.triangles) == n_pat
    assert 0.1 < len(busy["patella_cartilage"].mesh.triangles) / n_pat < 0.6
