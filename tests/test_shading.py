"""The colour camera's view of a session (c.colour): off is today's shader, each effect does what it should and only that."""

import dataclasses

import numpy as np
import pytest

from mreg.config import load_config
from mreg.geometry.camera import intrinsics_matrix
from mreg.sim import capture, shading
from mreg.sim.leg import leg_axes
from mreg.io.mesh import Mesh
from mreg.geometry.se3_np import look_at
from mreg.sim.render import SceneRaycaster, render_view
from mreg.sim.run import protocol_frames
from mreg.sim.scene_parts import MATERIALS, SceneMesh
from mreg.sim.shading import (ShadingError, SessionColour, SurgicalLight, colour_edge_ratio, draw_session_colour,
                              render_fields, shade_rgb, shade_session, yuyv_round_trip)

CFG = "mreg/configs/simulate.py"
K320 = intrinsics_matrix(300.0, 300.0, 159.5, 89.5)


def _sphere_mesh(radius, centre, n=48):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=n)
    return Mesh(np.asarray(m.vertices) + centre, np.asarray(m.triangles, np.int32), name="sphere")


def _plane_mesh(half=400.0, n=8):
    """A z = 0 plane (normal +z) of (2n)^2 triangles."""
    g = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(g, g)
    V = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    tri = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, i * (n + 1) + j + 1, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1
            tri += [[a, b, d], [a, d, c]]
    return Mesh(V, np.array(tri, np.int32), name="plane")


def _colour(lights, **kw):
    """A plain SessionColour for test scenes: grey everything, no blur, no drift, no blood."""
    base = dict(session=0, embalmed=0.0, albedo=tuple((0.5, 0.5, 0.5) for _ in MATERIALS), ks_scale=0.0,
                tex_offset_mm=(0.0, 0.0, 0.0), blood_cover=0.0, blood_rgb=(0.4, 0.03, 0.03), blood_offset_mm=(0.0, 0.0),
                margin_mm=4.0, lights=tuple(lights), ambient=0.05, exposure_target=0.18, exposure_drift=0.0,
                white_balance=(1.0, 1.0, 1.0), white_balance_drift=0.0, blur_px=0.0, noise_dn=0.0,
                chroma_subsampling=False)
    base.update(kw)
    return SessionColour(**base)


@pytest.fixture(scope="module")
def benches():
    """(cfg, bench with colour on, the same bench with colour off, frame specs)."""
    # the camera aimed at the knee (the view the auto exposure meters: its centre); offset views are twin_stats'
    cfg = load_config(CFG, ["tracker.probe_points=200", "static.n_poses=2", "static.frames_per_pose=1", "scene.view=centred"])
    on = capture.make_bench(cfg, 0)
    off = dataclasses.replace(on, colour=None)
    return cfg, on, off, protocol_frames(on, cfg)


@pytest.fixture(scope="module")
def frame_pairs(benches):
    _, on, off, specs = benches
    rc = capture.raycaster_for(on, np.eye(4))
    return [tuple(capture.capture_frame(b, s["T_world_cam"], np.eye(4), rng=np.random.default_rng(i), raycaster=rc,
                                        shade_seed=i) for b in (on, off)) for i, s in enumerate(specs)]


def test_colour_off_is_todays_shader_bit_for_bit(benches, frame_pairs):
    """c.colour.enabled=False: no SessionColour, and the frame's rgb is shade_rgb of today's colour view."""
    cfg, on, off, specs = benches
    cfg_off = load_config(CFG, ["tracker.probe_points=200", "colour.enabled=False"])
    assert capture.make_bench(cfg_off, 0).colour is None
    assert isinstance(on.colour, SessionColour)
    rc = capture.raycaster_for(off, np.eye(4))
    for i, (s, (_, f_off)) in enumerate(zip(specs, frame_pairs)):
        cv = render_view(rc, off.cam.K_colour, s["T_world_cam"], off.cam.colour.width, off.cam.colour.height,
                         fields=capture.COLOUR_FIELDS, adaptive=True)
        np.testing.assert_array_equal(f_off["rgb"], shade_rgb(cv, s["T_world_cam"], seed=i))
    assert render_fields(None) == capture.COLOUR_FIELDS


def test_colour_changes_rgb_only(frame_pairs):
    for f_on, f_off in frame_pairs:
        for k in f_on:
            if k != "rgb":
                np.testing.assert_array_equal(np.asarray(f_on[k]), np.asarray(f_off[k]), err_msg=k)
        assert np.abs(f_on["rgb"].astype(int) - f_off["rgb"]).mean() > 5.0


def test_edge_ratio_and_blown_out_femur_drop_below_the_targets(frame_pairs):
    """The femur's label edge is no colour step (ratio <= 3), and auto exposure leaves the femur unclipped."""
    for f_on, f_off in frame_pairs:
        fem = f_on["label"] == 1
        assert fem.sum() > 500
        r_on, r_off = colour_edge_ratio(f_on["rgb"], f_on["label"]), colour_edge_ratio(f_off["rgb"], f_off["label"])
        assert r_on <= 3.0 < r_off, (r_on, r_off)
        assert (f_on["rgb"][fem] >= 250).any(-1).mean() < 0.05


def test_colour_edge_ratio_of_a_step_and_of_a_blend():
    rng = np.random.default_rng(0)
    label = np.zeros((60, 80), np.uint8)
    label[:, 40:] = 1
    step = np.where(label[..., None] == 1, 200.0, 80.0) + rng.normal(0, 2, (60, 80, 3))
    ramp = np.clip((np.arange(80) - 30) / 20.0, 0, 1)[None, :, None] * 120 + 80 + rng.normal(0, 2, (60, 80, 3))
    assert colour_edge_ratio(step, label) > 20
    assert colour_edge_ratio(ramp, label) < 3
    assert np.isnan(colour_edge_ratio(step, np.zeros_like(label)))
    with pytest.raises(ShadingError, match="disagree"):
        colour_edge_ratio(step[:10], label)


def test_session_draws_repeat_per_session_and_differ_between_sessions(benches):
    cfg, on, _, _ = benches
    args = (np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    a, b = draw_session_colour(cfg.colour, 0, 3, *args), draw_session_colour(cfg.colour, 0, 3, *args)
    assert a == b
    others = [draw_session_colour(cfg.colour, 0, s, *args) for s in (4, 5, 6)] + [draw_session_colour(cfg.colour, 1, 3, *args)]
    for o in others:
        assert o != a and o.albedo != a.albedo and o.lights != a.lights
    # the draws span the configured ranges: tissue state, blood, margins, 1-2 world lights 0.8-1.5 m from the knee
    many = [draw_session_colour(cfg.colour, 0, s, *args) for s in range(40)]
    emb = np.array([c.embalmed for c in many])
    assert emb.min() < 0.15 and emb.max() > 0.85
    assert all(0.0 <= c.blood_cover <= 0.6 and 2.0 <= c.margin_mm <= 6.0 for c in many)
    world = [l for c in many for l in c.lights if l.position_world is not None]
    assert {sum(l.position_world is not None for l in c.lights) for c in many} == {1, 2}
    d = np.array([np.linalg.norm(l.position_world) for l in world])
    assert d.min() >= 800.0 and d.max() <= 1500.0
    assert all(l.position_world[2] > 0.6 * np.linalg.norm(l.position_world) for l in world)  # above the table
    # embalmed sessions: bone less saturated and darker than fresh ones
    bone = MATERIALS.index("bone")
    sat = np.array([(max(c.albedo[bone]) - min(c.albedo[bone])) / max(c.albedo[bone]) for c in many])
    assert sat[emb > 0.7].mean() < 0.8 * sat[emb < 0.3].mean()
    assert on.colour == draw_session_colour(cfg.colour, int(cfg.seed), 0, on.knee.femur_frame.distal_centre,
                                            leg_axes(on.knee).up)


def test_frames_of_a_session_vary_by_drift_and_noise_only(benches):
    _, on, _, specs = benches
    rc = capture.raycaster_for(on, np.eye(4))
    T = specs[0]["T_world_cam"]
    cv = render_view(rc, on.cam.K_colour, T, on.cam.colour.width, on.cam.colour.height, fields=render_fields(on.colour),
                     adaptive=True)
    a = shade_session(cv, T, on.colour, raycaster=rc, frame_seed=1)
    np.testing.assert_array_equal(a, shade_session(cv, T, on.colour, raycaster=rc, frame_seed=1))
    b = shade_session(cv, T, on.colour, raycaster=rc, frame_seed=2)
    diff = a.astype(float) - b
    assert 0.5 < np.abs(diff).mean() < 15.0  # the exposure's drift (3 %) and fresh noise, not another session


def test_smooth_normals_match_a_sphere_better_than_the_facets():
    c = np.array([0.0, 0.0, 0.0])
    rc = SceneRaycaster([SceneMesh(_sphere_mesh(60.0, c, n=12), 1, "bone")])
    T = look_at(np.array([0.0, -10.0, 400.0]), c, np.array([0.0, 1.0, 0.0]))
    r = render_view(rc, K320, T, 320, 180, fields=("normal_cam", "normal_smooth_cam", "contact_mm"))
    h = r["hit"]
    v, u = np.nonzero(h)
    z = r["depth_mm"][v, u]
    p_cam = np.stack([(u - K320[0, 2]) / K320[0, 0] * z, (v - K320[1, 2]) / K320[1, 1] * z, z], 1)
    c_cam = (np.linalg.inv(T) @ np.append(c, 1.0))[:3]
    n_true = (p_cam - c_cam) / np.linalg.norm(p_cam - c_cam, axis=1, keepdims=True)
    err = {k: np.degrees(np.arccos(np.clip(np.sum(r[k][v, u] * n_true, 1), -1, 1))) for k in ("normal_cam", "normal_smooth_cam")}
    assert np.mean(err["normal_smooth_cam"]) < 0.3 * np.mean(err["normal_cam"]), {k: e.mean() for k, e in err.items()}
    np.testing.assert_allclose(np.linalg.norm(r["normal_smooth_cam"][h], axis=1), 1.0, atol=1e-5)
    assert (np.sum(r["normal_smooth_cam"][h] * r["normal_cam"][h], 1) > 0.9).all()  # on the camera-facing side
    assert (r["contact_mm"][h] > 1e3).all()  # no soft tissue in this scene


def test_smooth_fields_leave_the_other_outputs_alone_and_match_the_exact_cast(benches):
    _, on, _, specs = benches
    rc = capture.raycaster_for(on, np.eye(4))
    T, cam = specs[0]["T_world_cam"], on.cam
    base = render_view(rc, cam.K_colour, T, 320, 180, fields=capture.COLOUR_FIELDS, adaptive=True)
    full = render_view(rc, cam.K_colour, T, 320, 180, fields=render_fields(on.colour), adaptive=True)
    exact = render_view(rc, cam.K_colour, T, 320, 180, fields=render_fields(on.colour), adaptive=False)
    for k in capture.COLOUR_FIELDS + ("depth_mm", "hit"):
        np.testing.assert_array_equal(base[k], full[k], err_msg=k)
    same = (full["label"] == exact["label"]) & full["hit"] & exact["hit"]
    assert np.mean(np.abs(full["contact_mm"] - exact["contact_mm"])[same] > 0.5) < 0.01
    assert np.mean(full["contact_material"][same] != exact["contact_material"][same]) < 0.01
    assert np.mean(np.sum(full["normal_smooth_cam"] * exact["normal_smooth_cam"], -1)[same] < 0.99) < 0.01


def test_contact_distance_blends_bone_towards_the_soft_tissue_it_meets():
    """A bone plane with a muscle block on it: the bone's colour bleeds towards the muscle's within the margin."""
    bone = _plane_mesh(200.0, n=40)
    block = Mesh(np.array([[x, y, z] for x in (-20.0, 200.0) for y in (-200.0, 200.0) for z in (0.0, 20.0)]),
                 np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                           [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32), name="block")
    rc = SceneRaycaster([SceneMesh(bone, 1, "bone"), SceneMesh(block, 4, "muscle")])
    T = look_at(np.array([0.0, 0.0, 400.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    r = render_view(rc, K320, T, 320, 180, fields=render_fields(_colour([])))
    fem = (r["label"] == 1) & r["hit"]
    v, u = np.nonzero(fem)
    x_mm = (u - K320[0, 2]) / K320[0, 0] * r["depth_mm"][v, u] * T[0, 0]  # world x of the bone pixels
    d = r["contact_mm"][v, u]
    far = x_mm < -40
    np.testing.assert_allclose(d[far], -20.0 - x_mm[far], atol=1.5)  # the distance to the block's face
    assert (r["contact_material"][v, u] == MATERIALS.index("muscle")).all()  # the material it blends towards
    albedo = [(0.8, 0.8, 0.8) if m == "bone" else (0.6, 0.1, 0.1) if m in ("muscle", "remnant") else (0.5, 0.5, 0.5)
              for m in MATERIALS]
    cam_light = SurgicalLight(position_cam=(0.0, 0.0, 0.0), aim_cam=(0.0, 0.0, 400.0), outer_deg=80.0, inner_deg=70.0)
    col = _colour([cam_light], albedo=tuple(albedo), shadows=False, margin_mm=5.0)
    img = shade_session(r, T, col).astype(float)
    g_over_r = img[v, u, 1] / np.maximum(img[v, u, 0], 1)
    near = (x_mm > -24.0) & (x_mm < -21.5)  # (the block's top edge hides the bone up to x = -21 mm)
    assert near.sum() > 20
    assert g_over_r[near].mean() < 0.93  # redder by the muscle
    assert abs(g_over_r[x_mm < -30].mean() - 1) < 0.01  # beyond the margin: the bone's own colour (grey)


def test_cast_shadow_darkens_a_point_behind_an_occluder():
    """An occluder between a world light and a plane, out of the camera's view: its shadow, and nothing else, darkens."""
    plane = SceneMesh(_plane_mesh(400.0), 4, "muscle")
    light_pos = np.array([300.0, 0.0, 600.0])
    occ = SceneMesh(_sphere_mesh(12.0, 0.8 * light_pos), 5, "metal")
    T = look_at(np.array([0.0, 0.0, 500.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    light = SurgicalLight(position_world=tuple(light_pos), aim_world=(0.0, 0.0, 0.0), inner_deg=40.0, outer_deg=60.0,
                          reference_mm=670.0, ambient=0.0)
    col = _colour([light], exposure_target=0.18)
    imgs = {}
    for name, parts in (("with", [plane, occ]), ("without", [plane])):
        rc = SceneRaycaster(parts)
        r = render_view(rc, K320, T, 320, 180, fields=render_fields(col))
        assert (r["label"] == 4).all()  # the occluder is out of view
        imgs[name] = shade_session(r, T, col, raycaster=rc).astype(float).mean(-1)
    # relative to a far corner (the auto exposure sets the overall level): the shadow at the centre, none elsewhere
    rel = {k: (im[80:100, 150:170].mean() / im[:30, :40].mean(), im[150:, 280:].mean() / im[:30, :40].mean())
           for k, im in imgs.items()}
    assert rel["with"][0] < 0.5 * rel["without"][0], rel
    assert abs(rel["with"][1] - rel["without"][1]) < 0.03 * rel["without"][1], rel
    with pytest.raises(ShadingError, match="raycaster"):
        shade_session(r, T, col)


def test_shadow_map_refinement_matches_casting_every_pixel(benches):
    from mreg.sim.render import blocked_segments

    _, on, _, specs = benches
    rc = capture.raycaster_for(on, np.eye(4))
    T, K = specs[0]["T_world_cam"], on.cam.K_colour
    W, H = on.cam.colour.width, on.cam.colour.height
    r = render_view(rc, K, T, W, H, fields=())
    xn, yn, _, _ = shading._view_grid(K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H)
    light = next(l for l in on.colour.lights if l.position_world is not None)
    Lp, _ = shading._light_cam(light, T)
    fast = shading._shadow_map(rc, T, Lp, r["depth_mm"], r["hit"], xn, yn, 2)
    v, u = np.nonzero(r["hit"])
    z = r["depth_mm"][v, u]
    exact = np.ones((H, W), np.float32)
    exact[v, u] = ~blocked_segments(rc, T, Lp, (xn[0, u] * z, yn[v, 0] * z, z), tol_mm=1.5)
    h = r["hit"]
    assert 0.01 < 1 - exact[h].mean() < 0.9  # some shadow in view
    assert (np.abs(fast - exact)[h] > 0.5).mean() < 0.005


def test_auto_exposure_keeps_the_image_level_when_the_lights_brighten(benches):
    _, on, _, specs = benches
    rc = capture.raycaster_for(on, np.eye(4))
    T = specs[0]["T_world_cam"]
    cv = render_view(rc, on.cam.K_colour, T, 640, 360, fields=render_fields(on.colour), adaptive=True)
    a = shade_session(cv, T, on.colour, raycaster=rc)
    bright = dataclasses.replace(on.colour, lights=tuple(dataclasses.replace(l, intensity=4 * l.intensity)
                                                         for l in on.colour.lights))
    b = shade_session(cv, T, bright, raycaster=rc)
    fixed, fixed_bright = shade_rgb(cv, T, seed=0), shade_rgb(cv, T, seed=0, light=SurgicalLight(intensity=4 * 1.25))
    assert fixed_bright.mean() > 1.3 * fixed.mean()  # the fixed gain of colour.enabled=False follows the light
    # auto exposure takes most of it out (the room behind the wound is lit by the ambient light, not the lamps)
    assert abs(a.mean() - b.mean()) < 0.25 * abs(fixed_bright.mean() - fixed.mean()) * a.mean() / fixed.mean()


def test_yuyv_shares_chroma_between_pixel_pairs():
    rng = np.random.default_rng(0)
    rgb = rng.integers(70, 180, (8, 10, 3), dtype=np.uint8)
    out = yuyv_round_trip(rgb)
    import cv2

    ycc, ycc_in = (cv2.cvtColor(im, cv2.COLOR_RGB2YCrCb).astype(int) for im in (out, rgb))
    pair_diff = np.abs(ycc[:, 0::2, 1:] - ycc[:, 1::2, 1:])  # one chroma per pair (up to rounding and gamut clipping)
    assert np.median(pair_diff) <= 1 and np.mean(pair_diff <= 2) > 0.9
    assert np.abs(ycc[..., 0] - ycc_in[..., 0]).mean() < 2  # the luma stays
    flat = np.full((4, 6, 3), (120, 80, 60), np.uint8)
    np.testing.assert_allclose(yuyv_round_trip(flat), flat, atol=2)


def test_a_material_without_shading_parameters_is_named():
    with pytest.raises(ShadingError, match="'unobtainium'"):
        shading._mat("unobtainium")
    for m in MATERIALS:
        shading._mat(m)
