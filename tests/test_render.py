"""Ray-casting renderer and shading: pixel-centre convention, labels, normals, occlusion, poses."""

import numpy as np
import open3d as o3d
import pytest

from mreg.geometry.camera import intrinsics_matrix
from mreg.io.frames import LABELS
from mreg.io.mesh import Mesh
from mreg.sim.anatomy import load_bone
from mreg.geometry.se3_np import look_at
from mreg.sim.render import (FIELDS, RenderError, SceneRaycaster, blocked_segments, render_view, render_views,
                              visible_from)
from mreg.sim.scene_parts import SceneMesh
from mreg.sim.shading import SurgicalLight, shade_rgb




def plane(z0=0.0, half=400.0, tilt=0.0):
    V = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    c, s = np.cos(tilt), np.sin(tilt)
    V = V @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T + [0, 0, z0]
    return Mesh(V, np.array([[0, 1, 2], [0, 2, 3]], np.int32), name="plane")


def o3d_distance(mesh, points):
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return sc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def world_points(r, T_world_cam):
    K = r["K"]
    H, W = r["depth_mm"].shape
    v, u = np.nonzero(r["hit"])
    z = r["depth_mm"][v, u].astype(np.float64)
    p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return p @ T_world_cam[:3, :3].T + T_world_cam[:3, 3], v, u


@pytest.fixture(scope="module")
def femur():
    return load_bone("femur")


K160 = intrinsics_matrix(150.0, 152.0, 79.3, 60.7)  # off-centre principal point, fx != fy


def test_depth_of_fronto_parallel_plane_is_exact_z():
    rc = SceneRaycaster([SceneMesh(plane(), LABELS["background"], "table")])
    T = look_at(np.array([0.0, 0.0, 500.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    r = render_view(rc, K160, T, 160, 120)
    assert r["hit"].all()
    np.testing.assert_allclose(r["depth_mm"], 500.0, atol=1e-3)


@pytest.mark.parametrize("which", ["plane", "femur"])
def test_deprojected_pixels_lie_on_the_surface(which, femur):
    """x = (u - cx)/fx * z with integer pixel centres reproduces the hit point (checks the +0.5 trap)."""
    if which == "plane":
        mesh = plane(tilt=0.6)
        T = look_at(np.array([30.0, -200.0, 420.0]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    else:
        mesh = femur
        c = femur.vertices[femur.vertices[:, 2] < -250].mean(0)
        T = look_at(c + np.array([260.0, 40.0, 30.0]), c, np.array([0.0, 0.0, 1.0]))
    rc = SceneRaycaster([SceneMesh(mesh, LABELS["femur"], "bone")])
    r = render_view(rc, K160, T, 160, 120)
    assert r["hit"].sum() > 500
    p, _, _ = world_points(r, T)
    d = o3d_distance(mesh, p)
    assert d.max() < 0.01, d.max()
    # With Open3D's +0.5 convention the points would be off the surface.
    K_shift = K160.copy()
    K_shift[:2, 2] += 0.5
    r2 = dict(r, K=K_shift)
    p2, _, _ = world_points(r2, T)
    assert np.median(o3d_distance(mesh, p2)) > 0.05


def test_labels_normals_and_materials_match_the_mesh_hit(femur):
    c = femur.vertices[femur.vertices[:, 2] < -250].mean(0)
    box = o3d.geometry.TriangleMesh.create_box(15, 15, 120)
    box.translate(c + np.array([60.0, -7.5, -60.0]))
    box = Mesh(np.asarray(box.vertices), np.asarray(box.triangles).astype(np.int32), name="box")
    back = plane(half=600).transformed(np.array([[0, 0, 1, -120.0], [0, 1, 0, 0], [-1, 0, 0, c[2]], [0, 0, 0, 1]]).astype(float))
    parts = [SceneMesh(femur, LABELS["femur"], "bone"), SceneMesh(box, LABELS["instrument"], "metal"),
             SceneMesh(back, LABELS["background"], "drape")]
    rc = SceneRaycaster(parts)
    T = look_at(c + np.array([300.0, 0.0, 0.0]), c, np.array([0.0, 0.0, 1.0]))
    r = render_view(rc, K160, T, 160, 120)
    p, v, u = world_points(r, T)
    lab = r["label"][v, u]
    for part in parts:
        sel = lab == part.label
        assert sel.sum() > 50, part.material
        assert o3d_distance(part.mesh, p[sel]).max() < 0.01
        assert np.all(r["material"][v, u][sel] == part.material_id)
    assert np.all(r["label"][~r["hit"]] == 0) and np.all(r["material"][~r["hit"]] == -1)
    # Normals: unit, facing the camera, equal to the hit triangle's normal up to sign.
    n = r["normal_cam"][v, u]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    rays = np.stack([(u - K160[0, 2]) / K160[0, 0], (v - K160[1, 2]) / K160[1, 1], np.ones(len(u))], 1)
    assert np.all(np.sum(n * rays, 1) < 0)
    gid, pid = r["geometry_id"][v, u], r["primitive_id"][v, u]
    for g, part in enumerate(parts):
        sel = gid == g
        tri = part.mesh.vertices[part.mesh.triangles[pid[sel]]]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        fn_cam = fn @ T[:3, :3]
        assert np.all(np.abs(np.sum(fn_cam * n[sel], 1)) > 0.9999)
    # Barycentric coordinates reproduce the hit point.
    uv = r["uv"][v, u]
    g0 = gid == 0
    tri = femur.vertices[femur.triangles[pid[g0]]]
    q = tri[:, 0] * (1 - uv[g0, :1] - uv[g0, 1:]) + tri[:, 1] * uv[g0, :1] + tri[:, 2] * uv[g0, 1:]
    assert np.abs(q - p[g0]).max() < 0.01


def test_posed_scene_equals_transformed_meshes(femur):
    T_world_scene = np.eye(4)
    a = 0.4
    T_world_scene[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T_world_scene[:3, 3] = [12.0, -30.0, 250.0]
    c = T_world_scene[:3, :3] @ femur.vertices[femur.vertices[:, 2] < -250].mean(0) + T_world_scene[:3, 3]
    T = look_at(c + np.array([200.0, 150.0, 60.0]), c, np.array([0.0, 0.0, 1.0]))
    r1 = render_view(SceneRaycaster([SceneMesh(femur, 1, "bone")]).posed(T_world_scene), K160, T, 160, 120)
    r2 = render_view(SceneRaycaster([SceneMesh(femur.transformed(T_world_scene), 1, "bone")]), K160, T, 160, 120)
    assert r1["hit"].sum() > 300
    assert (r1["hit"] != r2["hit"]).sum() <= 2
    both = r1["hit"] & r2["hit"]
    assert np.abs(r1["depth_mm"][both] - r2["depth_mm"][both]).max() < 0.01


def test_visible_from_finds_an_occluder():
    target = plane(z0=0.0)
    occ = plane(z0=100.0, half=30.0)
    origin = np.array([0.0, 0.0, 300.0])
    pts = np.array([[0.0, 0.0, 0.0], [5.0, -8.0, 0.0], [200.0, 150.0, 0.0], [0.0, 0.0, -50.0]])
    with_occ = SceneRaycaster([SceneMesh(target, 0, "table"), SceneMesh(occ, 5, "metal")])
    without = SceneRaycaster([SceneMesh(target, 0, "table")])
    np.testing.assert_array_equal(visible_from(with_occ, origin, pts), [False, False, True, False])
    np.testing.assert_array_equal(visible_from(without, origin, pts), [True, True, True, False])


def test_blocked_segments_agree_with_the_first_hit_along_each_segment(femur):
    """The any-hit query on the shortened segment equals 'first hit nearer than dist - tol' of a closest-hit cast."""
    rc, T, _ = _two_view_scene(femur)
    r = render_view(rc, K160, T, 160, 120)
    p_world, _, _ = world_points(r, T)
    T_cam_world = np.linalg.inv(T)
    p_cam = (p_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]).astype(np.float32)
    origin_cam = np.array([40.0, 0.0, 0.0])  # a second imager 40 mm to the right: an occlusion band
    blocked = blocked_segments(rc, T, origin_cam, p_cam, tol_mm=0.5)
    o_w = T[:3, :3] @ origin_cam + T[:3, 3]
    d = p_world - o_w
    dist = np.linalg.norm(d, axis=1)
    t = rc.cast(np.broadcast_to(o_w, d.shape), d / dist[:, None])["t_hit"]
    reference = t < dist - 0.5
    assert 50 < reference.sum() < 0.5 * len(reference)  # both kinds of segment occur
    assert (blocked != reference).sum() <= 0.001 * len(reference)  # float32 round-off at the threshold only
    np.testing.assert_array_equal(visible_from(rc, o_w, p_world), ~blocked_segments(rc, np.eye(4), o_w, p_world))
    assert not blocked_segments(rc, T, origin_cam, origin_cam[None] + [[0.0, 0.0, 0.3]]).any()  # within tol


def test_bad_inputs_raise_clear_errors(femur):
    rc = SceneRaycaster([SceneMesh(femur, 1, "bone")])
    with pytest.raises(RenderError, match="K must be"):
        render_view(rc, np.eye(2), np.eye(4), 16, 12)
    with pytest.raises(RenderError, match="rigid"):
        render_view(rc, K160, np.diag([2.0, 1, 1, 1]), 16, 12)
    with pytest.raises(RenderError, match="origins"):
        rc.cast(np.zeros((3, 3)), np.zeros((2, 3)))
    with pytest.raises(RenderError, match="at least one"):
        SceneRaycaster([])


def test_shading_is_uint8_saturated_and_deterministic(femur):
    c = femur.vertices[femur.vertices[:, 2] < -250].mean(0)
    back = plane(half=500).transformed(np.array([[0, 0, 1, -90.0], [0, 1, 0, 0], [-1, 0, 0, c[2]], [0, 0, 0, 1]]).astype(float))
    rc = SceneRaycaster([SceneMesh(femur, 1, "cartilage"), SceneMesh(back, 4, "muscle")])
    T = look_at(c + np.array([400.0, 0.0, 0.0]), c, np.array([0.0, 0.0, 1.0]))
    K = intrinsics_matrix(300.0, 300.0, 160.0, 90.0)
    r = render_view(rc, K, T, 320, 180)
    a = shade_rgb(r, T, seed=7)
    assert a.dtype == np.uint8 and a.shape == (180, 320, 3)
    np.testing.assert_array_equal(a, shade_rgb(r, T, seed=7))
    assert np.abs(a.astype(int) - shade_rgb(r, T, seed=8)).mean() > 1.0
    # Saturated highlights on the wet cartilage under the surgical light, none without speculars.
    bright = (a == 255).all(-1) & r["hit"]
    assert bright.sum() > 10
    dim = shade_rgb(r, T, seed=7, light=SurgicalLight(intensity=0.3))
    assert (dim == 255).all(-1).sum() < bright.sum()
    # Bone/cartilage reads lighter than muscle; muscle redder than it is green.
    fem, mus = r["label"] == 1, r["label"] == 4
    assert a[fem].mean() > a[mus].mean()
    assert a[mus][:, 0].mean() > 1.5 * a[mus][:, 1].mean()


def _two_view_scene(femur):
    c = femur.vertices[femur.vertices[:, 2] < -250].mean(0)
    back = plane(half=500).transformed(np.array([[0, 0, 1, -90.0], [0, 1, 0, 0], [-1, 0, 0, c[2]], [0, 0, 0, 1]]).astype(float))
    rc = SceneRaycaster([SceneMesh(femur, 1, "cartilage"), SceneMesh(back, 4, "muscle")])
    T = look_at(c + np.array([400.0, 0.0, 0.0]), c, np.array([0.0, 0.0, 1.0]))
    T_rgb = T.copy()
    T_rgb[:3, 3] += 15.0 * T[:3, 0]  # colour camera 15 mm beside the depth imager
    return rc, T, T_rgb


def test_render_views_one_cast_equals_separate_renders(femur):
    rc, T, T_rgb = _two_view_scene(femur)
    K2 = intrinsics_matrix(140.0, 141.0, 70.2, 50.9)
    one = render_views(rc, [(K160, T, 160, 120), (K2, T_rgb, 150, 100)])
    for r, (K, TT, W, H) in zip(one, [(K160, T, 160, 120), (K2, T_rgb, 150, 100)]):
        ref = render_view(rc, K, TT, W, H)
        assert set(r) == set(ref)
        for k in FIELDS:
            np.testing.assert_array_equal(r[k], ref[k], err_msg=k)
            assert r[k].shape[:2] == (H, W)
    assert not np.array_equal(one[0]["label"][:100, :150], one[1]["label"])  # the views differ


def test_fields_select_outputs_without_changing_them(femur):
    rc, T, _ = _two_view_scene(femur)
    full = render_view(rc, K160, T, 160, 120)
    d = render_view(rc, K160, T, 160, 120, fields=())
    assert set(d) == {"depth_mm", "hit", "K", "T_world_cam", "T_world_scene"}
    np.testing.assert_array_equal(d["depth_mm"], full["depth_mm"])
    some = render_view(rc, K160, T, 160, 120, fields=("label", "normal_cam"))
    assert "material" not in some and "uv" not in some
    np.testing.assert_array_equal(some["normal_cam"], full["normal_cam"])
    np.testing.assert_array_equal(some["label"], full["label"])
    # Scene-frame normals are the camera-frame ones rotated back (up to the facing flip).
    n_scene_from_cam = full["normal_cam"] @ T[:3, :3].T  # T_world_scene = I here
    dots = np.sum(n_scene_from_cam * full["normal_scene"], -1)[full["hit"]]
    np.testing.assert_allclose(np.abs(dots), 1.0, atol=1e-5)
    with pytest.raises(RenderError, match="unknown render field"):
        render_view(rc, K160, T, 16, 12, fields=("depth", "colour"))
    with pytest.raises(RenderError, match="entries for"):
        render_views(rc, [(K160, T, 16, 12)] * 2, fields=[None, None, None])


def test_shading_is_blocking_invariant_and_uses_scene_normals_consistently(femur, monkeypatch):
    import mreg.sim.shading as shading

    rc, _, T = _two_view_scene(femur)
    K = intrinsics_matrix(300.0, 300.0, 160.0, 90.0)
    r = render_view(rc, K, T, 320, 180)
    a = shade_rgb(r, T, seed=3)
    monkeypatch.setattr(shading, "_CHUNK_PIXELS", 1000)  # many small row blocks
    np.testing.assert_array_equal(shade_rgb(r, T, seed=3), a)
    # Without normal_scene the shader rotates normal_cam itself: same image up to ties.
    r2 = {k: v for k, v in r.items() if k != "normal_scene"}
    b = shade_rgb(r2, T, seed=3)
    assert (np.abs(a.astype(int) - b) > 2).any(-1).mean() < 0.002


def test_shininess_table_matches_power():
    from mreg.sim.scene_parts import MATERIALS
    from mreg.sim.shading import _MAT, _SPEC_Q, _spec_table

    tab = _spec_table().reshape(-1, _SPEC_Q)
    x = np.random.default_rng(0).uniform(0, 1, 5000)
    q = np.round(x * (_SPEC_Q - 1)).astype(int)
    for i, m in enumerate(MATERIALS):
        ref = x ** _MAT[m][4]
        assert np.abs(tab[i + 1, q] - ref).max() < 0.02, m


def test_hit_column_span_and_render_outputs_outside_it():
    from mreg.sim.blocks import hit_column_span

    h = np.zeros((3, 10), bool)
    assert hit_column_span(h) == (0, 0)
    h[1, 4], h[2, 7] = True, True
    assert hit_column_span(h) == (4, 8)
    # a view whose left part misses everything: normals there are zero, as at every miss
    rc = SceneRaycaster([SceneMesh(plane(half=40.0), LABELS["background"], "table")])
    T = look_at(np.array([-60.0, 0.0, 300.0]), np.array([-60.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    r = render_view(rc, K160, T, 160, 120, fields=("normal_cam",))
    assert r["hit"].any() and not r["hit"][:, :40].any()
    assert not r["normal_cam"][~r["hit"]].any()
    np.testing.assert_allclose(np.linalg.norm(r["normal_cam"][r["hit"]], axis=-1), 1.0, atol=1e-5)
