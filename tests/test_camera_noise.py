"""D415 model: modes, Intel's noise formula, bias field, invalid pixels, alignment.

The scenes are rendered here with Open3D's RaycastingScene (our own rays, pixel centres at
integer coordinates), independent of mreg.sim.render.
"""

import dataclasses

import numpy as np
import open3d as o3d
import pytest

from mreg.geometry.camera import deproject_depth
from mreg.sim import d415, d415_invalid, d415_noise


# ----------------------------------------------------------------------------- helpers


def box_mesh(lo, hi):
    m = o3d.geometry.TriangleMesh.create_box(*(np.subtract(hi, lo)))
    m.translate(np.asarray(lo, float))
    return o3d.t.geometry.TriangleMesh.from_legacy(m)


def scene_of(*boxes):
    s = o3d.t.geometry.RaycastingScene()
    for lo, hi in boxes:
        s.add_triangles(box_mesh(lo, hi))
    return s


def render(scene, cam):
    """(z-depth (H, W), normals (H, W, 3)) from the depth imager, 0 where no hit."""
    H, W, K = cam.depth.height, cam.depth.width, cam.K_depth
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    rays = np.concatenate([np.zeros((H, W, 3)), d], -1).astype(np.float32)
    r = scene.cast_rays(o3d.core.Tensor(rays))
    t = r["t_hit"].numpy()
    z = np.where(np.isfinite(t), t, 0.0).astype(np.float32)  # |d_z| = 1, so t is z
    return z, r["primitive_normals"].numpy()


def visible_fn_of(scene, tol_mm=1.0):
    def visible(origin, points):
        d = points - origin[None, :]
        rays = np.concatenate([np.broadcast_to(origin, d.shape), d], -1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return t >= 1.0 - tol_mm / np.linalg.norm(d, axis=-1)
    return visible


def tilted_plane(cam, tilt_rad, z0=500.0):
    """Exact z-depth and normals of a plane through (0, 0, z0) tilted about the y axis."""
    n = np.array([np.sin(tilt_rad), 0.0, -np.cos(tilt_rad)])
    d = deproject_depth(np.ones((cam.depth.height, cam.depth.width)), cam.K_depth)
    z = (n @ [0, 0, z0]) / (d @ n)
    z = np.where(z > 0, z, 0.0).astype(np.float32)
    return z, np.broadcast_to(n, d.shape).astype(np.float32)


NO_BIAS = dict(bias_rms_mm=0.0, quantise=False)


# ----------------------------------------------------------------------------- modes


def test_modes_intrinsics_and_extrinsics():
    for w, h in d415.DEPTH_MODES:
        cam = d415.d415(w, h)
        assert cam.depth.width == w and cam.depth.height == h
        assert cam.depth.fx == pytest.approx(940.0 * h / 720)
        assert abs(cam.depth.cx - (w - 1) / 2) < 2 and abs(cam.depth.cy - (h - 1) / 2) < 3
        hfov, vfov = cam.depth.fov_deg
        assert 38 < vfov < 44 and (50 < hfov < 56 if w / h < 1.5 else 64 < hfov < 70)
    cam = d415.d415()
    assert (cam.depth.width, cam.depth.height) == (640, 360) == (cam.colour.width, cam.colour.height)
    assert 67 < cam.colour.fov_deg[0] < 71 and 40 < cam.colour.fov_deg[1] < 44
    np.testing.assert_allclose(cam.T_colour_depth @ cam.T_depth_colour, np.eye(4), atol=1e-12)
    # colour optical centre sits ~15 mm on the -x side of the left imager; right imager at +55 mm
    assert cam.T_depth_colour[0, 3] == pytest.approx(-15.1, abs=0.3)
    np.testing.assert_allclose(cam.right_imager_origin_mm, [55.0, 0, 0])
    assert d415.d415(480, 270).colour.width == 640  # no 480x270 colour mode
    assert d415.d415(depth_unit_mm=0.1).depth_unit_mm == 0.1
    with pytest.raises(d415.UnsupportedModeError, match="640x361"):
        d415.d415(640, 361)
    with pytest.raises(d415.UnsupportedModeError):
        d415.d415(640, 360, colour_width=480, colour_height=270)
    with pytest.raises(d415_noise.CameraError, match="unknown D415 field"):
        d415.d415(baseline=50.0)


def test_min_z_and_max_range_invalidation():
    cam = d415.d415()
    assert cam.min_z_mm == pytest.approx(470.0 * 55.0 / 126)
    assert d415.d415(1280, 720).min_z_mm == pytest.approx(2 * cam.min_z_mm)
    shifted = d415.d415(disparity_shift_px=50)
    assert shifted.min_z_mm == pytest.approx(470.0 * 55 / 176) and shifted.max_z_disparity_mm == pytest.approx(470.0 * 55 / 50)
    near = np.full((360, 640), 0.97 * cam.min_z_mm, np.float32)
    ok = np.full((360, 640), 1.03 * cam.min_z_mm, np.float32)
    far = np.full((360, 640), 4100.0, np.float32)
    assert d415_invalid.range_invalid(near, cam).all()
    assert not d415_invalid.range_invalid(ok, cam).any()
    assert d415_invalid.range_invalid(far, cam).all()
    assert not d415_invalid.range_invalid(far, cam, dict(max_range_mm=5000.0)).any()
    _, valid = d415.capture_depth(near, None, None, cam, None, np.random.default_rng(0), dict(enabled=False))
    assert not valid.any()
    assert d415_invalid.range_invalid(np.full((360, 640), 1.05 * shifted.max_z_disparity_mm, np.float32), shifted).all()
    assert not d415_invalid.range_invalid(np.full((360, 640), 0.95 * shifted.max_z_disparity_mm, np.float32), shifted).any()


# ----------------------------------------------------------------------------- noise


@pytest.mark.parametrize("z", [400.0, 550.0, 700.0])
def test_axial_rms_matches_intel_formula(z):
    cam = d415.d415(1280, 720)
    depth = np.full((720, 1280), z, np.float32)
    out = d415_noise.apply_depth_noise(depth, cam, np.random.default_rng(1), NO_BIAS)
    expected = d415_noise.axial_rms_mm(z, cam.depth.fx, 55.0, 0.08)
    assert expected == pytest.approx(z * z * 0.08 / (940 * 55))
    rms = np.sqrt(np.mean((out - z) ** 2))
    assert rms == pytest.approx(expected, rel=0.15)


def test_axial_rms_grows_at_lower_resolution():
    cam = d415.d415(640, 360)
    depth = np.full((360, 640), 550.0, np.float32)
    out = d415_noise.apply_depth_noise(depth, cam, np.random.default_rng(2), NO_BIAS)
    rms = np.sqrt(np.mean((out - 550.0) ** 2))
    assert rms == pytest.approx(d415_noise.axial_rms_mm(550.0, 470.0), rel=0.15)
    assert rms == pytest.approx(2 * d415_noise.axial_rms_mm(550.0, 940.0), rel=0.15)


def test_disparity_noise_is_spatially_correlated_as_configured():
    # Gaussian-filtered white noise with sigma s has lag-1 correlation exp(-1 / (4 s^2))
    rng = np.random.default_rng(3)
    for s in (1.0, 2.0):
        n = d415_noise.correlated_normal(rng, (360, 640), s).astype(np.float64)
        assert n.std() == pytest.approx(1.0, rel=0.05)
        r = np.mean(n[:, 1:] * n[:, :-1]) / np.mean(n * n)
        assert r == pytest.approx(np.exp(-1 / (4 * s * s)), abs=0.04)
    n = d415_noise.correlated_normal(rng, (360, 640), 0.0).astype(np.float64)
    assert abs(np.mean(n[:, 1:] * n[:, :-1])) < 0.01


def test_bias_field_rms_scales_with_z_squared_and_is_fixed_per_device():
    cam = d415.d415()
    only_bias = dict(subpixel_rms_px=0.0, quantise=False)
    err = {}
    for z in (500.0, 1000.0):
        out = d415_noise.apply_depth_noise(np.full((360, 640), z, np.float32), cam, np.random.default_rng(4), only_bias)
        err[z] = out - z
    rms500 = np.sqrt(np.mean(err[500.0] ** 2))
    assert rms500 == pytest.approx(0.5, rel=0.15)
    assert np.sqrt(np.mean(err[1000.0] ** 2)) == pytest.approx(4 * rms500, rel=0.05)
    # same device, another frame rng: the same field; a smooth one (neighbours almost equal)
    again = d415_noise.apply_depth_noise(np.full((360, 640), 500.0, np.float32), cam, np.random.default_rng(99), only_bias) - 500
    np.testing.assert_allclose(again, err[500.0], atol=1e-4)
    e = err[500.0].astype(np.float64)
    assert np.corrcoef(e[:, 1:].ravel(), e[:, :-1].ravel())[0, 1] > 0.99
    other = d415_noise.apply_depth_noise(np.full((360, 640), 500.0, np.float32), cam, np.random.default_rng(4),
                                dict(only_bias, device_seed=7)) - 500
    assert abs(np.corrcoef(other.ravel(), e.ravel())[0, 1]) < 0.9
    # drift: moves the field slowly, same RMS order
    f0 = d415_noise.bias_field_mm(360, 640, dict(bias_drift_rms_mm=0.2), time_s=0.0)
    f1 = d415_noise.bias_field_mm(360, 640, dict(bias_drift_rms_mm=0.2), time_s=1.0)
    f30 = d415_noise.bias_field_mm(360, 640, dict(bias_drift_rms_mm=0.2), time_s=30.0)
    d1, d30 = np.sqrt(np.mean((f1 - f0) ** 2)), np.sqrt(np.mean((f30 - f0) ** 2))
    assert 0 < d1 < d30 < 0.5


def test_random_part_after_plane_fit_with_default_config():
    """Defaults on (bias + noise + 1 mm quantisation): a plane fit leaves the random part."""
    cam = d415.d415()
    z = 550.0
    out = d415_noise.apply_depth_noise(np.full((360, 640), z, np.float32), cam, np.random.default_rng(5))
    bias = d415_noise.bias_field_mm(360, 640) * (z / 500.0) ** 2
    resid = out - z - bias
    expected = np.sqrt(d415_noise.axial_rms_mm(z, cam.depth.fx) ** 2 + cam.depth_unit_mm ** 2 / 12)  # + quantisation
    assert np.sqrt(np.mean(resid ** 2)) == pytest.approx(expected, rel=0.15)


def test_quantisation_to_depth_unit():
    for unit in (1.0, 0.1):
        cam = d415.d415(depth_unit_mm=unit)
        z = np.random.default_rng(6).uniform(300, 900, (360, 640)).astype(np.float32)
        out = d415_noise.apply_depth_noise(z, cam, np.random.default_rng(7))
        q = out.astype(np.float64) / unit
        np.testing.assert_allclose(q, np.rint(q), atol=1e-3)
        assert len(np.unique(out)) > 100


# ----------------------------------------------------------------------------- invalid pixels


def test_stereo_occlusion_band_side_and_width():
    cam = d415.d415()
    zf, zb = 450.0, 700.0
    scene = scene_of(((-1500, -1500, zb), (1500, 1500, zb + 10)), ((-40, -40, zf), (40, 40, zf + 50)))
    depth, normals = render(scene, cam)
    occl = d415_invalid.occlusion_invalid(depth, cam, visible_fn_of(scene))
    row = int(round(cam.depth.cy))
    on_box = np.nonzero(depth[row] < 0.5 * (zf + zb))[0]
    u_left, u_right = on_box.min(), on_box.max()
    assert not occl[row, u_left:u_right + 1].any()  # the box face is seen by both imagers
    # right imager at +x: it looks past the box's -x side, so the shadow lies at smaller u
    assert cam.right_imager_origin_mm[0] > 0
    band = np.nonzero(occl[row])[0]
    assert band.size and band.max() < u_left and not occl[row, u_right + 1:].any()
    assert band.max() == u_left - 1  # the band touches the box edge
    assert np.all(np.diff(band) == 1)  # one contiguous band
    predicted_px = cam.depth.fx * cam.baseline_mm * (1 / zf - 1 / zb)  # = fx * B (zb - zf) / (zf zb)
    assert band.size == pytest.approx(predicted_px, abs=2)
    # capture with noise off shows the same band as invalid pixels
    _, valid = d415.capture_depth(depth, normals, None, cam, visible_fn_of(scene), np.random.default_rng(0),
                               dict(enabled=False))
    assert not valid[row, band].any() and valid[row, u_left:u_right + 1].all()


def test_left_edge_invalid_band_of_the_right_imager():
    cam = d415.d415()
    z = 600.0
    band = d415_invalid.right_fov_invalid(np.full((360, 640), z, np.float32), cam)
    width = band[180].sum()
    assert width == pytest.approx(cam.depth.fx * cam.baseline_mm / z, abs=1)
    assert band[:, :width].all() and not band[:, width:].any()


def test_grazing_dropout_increases_with_tilt():
    cam = d415.d415(424, 240)
    rng = np.random.default_rng(8)
    fractions = []
    for tilt_deg in (0, 30, 50, 65, 75, 80):
        z, n = tilted_plane(cam, np.radians(tilt_deg))
        has = z > 0
        m = d415_invalid.grazing_invalid(z, n, cam, rng)
        fractions.append(m[has].mean())
        ang = d415_invalid.incidence_angle(z, n, cam)
        assert not m[has & (ang < np.radians(70))].any()
    assert fractions[0] == fractions[1] == 0
    assert all(b > a for a, b in zip(fractions[2:], fractions[3:]))
    assert fractions[-1] > 0.2
    # the incidence angle at the principal point is the tilt
    z, n = tilted_plane(cam, np.radians(40))
    ang = d415_invalid.incidence_angle(z, n, cam)
    assert np.degrees(ang[int(cam.depth.cy), int(cam.depth.cx)]) == pytest.approx(40, abs=0.2)


def test_specular_spot_where_the_light_mirrors_into_the_imager():
    cam = d415.d415(424, 240)
    zp = 500.0
    z = np.full((240, 424), zp, np.float32)
    n = np.broadcast_to([0.0, 0.0, -1.0], (240, 424, 3))
    material = np.zeros((240, 424), np.int64)
    material[:, :100] = 1
    cfg = dict(material_specularity=(1.0, 0.0))  # material 1 is matte
    light = np.zeros(3)  # a light at the left imager: its mirror point is straight ahead
    spec = d415_invalid.material_specularity(material, cfg)
    m = d415_invalid.specular_invalid(z, n, spec, light, cam, cfg)
    assert not m[:, :100].any()
    # left imager: n.h = cos(view angle); the spot is the disc where that exceeds thr^(1/shininess)
    c = d415_noise.default_noise_config()
    theta = np.arccos(c.specular_threshold ** (1 / c.specular_shininess))
    r_px = cam.depth.fx * np.tan(theta)
    v, u = np.mgrid[:240, :424]
    d_left = np.hypot(u - cam.depth.cx, v - cam.depth.cy)
    d_right = np.hypot(u - cam.depth.cx - cam.depth.fx * 55 / (2 * zp), v - cam.depth.cy)  # right mirror point: midway
    assert m[(d_left < r_px - 1.5) & (u >= 100)].all()
    assert not m[(d_left > r_px + 1.5) & (d_right > 1.1 * r_px + 1.5)].any()
    assert m[(d_right < 0.9 * r_px - 1.5) & (u >= 100)].all()
    assert not d415_invalid.specular_invalid(z, n, spec, None, cam, cfg).any()


def test_material_specularity_table_follows_the_scene_materials():
    scene_parts = pytest.importorskip("mreg.sim.scene_parts")
    assert tuple(d415_noise.SPECULARITY_BY_MATERIAL) == tuple(scene_parts.MATERIALS)
    ids = np.array([[-1, scene_parts.MATERIAL_IDS["metal"], scene_parts.MATERIAL_IDS["drape"], 99]])
    np.testing.assert_allclose(d415_invalid.material_specularity(ids), [[0.0, 1.0, 0.0, 0.0]])


def test_flying_pixels_only_at_depth_edges_and_between_the_surfaces():
    z = np.full((60, 80), 400.0, np.float32)
    z[:, 40:] = 600.0
    rng = np.random.default_rng(9)
    out, drop = d415_invalid.flying_pixels(z, rng)
    changed = (out != z) | drop
    assert not changed[:, :39].any() and not changed[:, 41:].any()
    assert changed[:, 39:41].mean() > 0.5
    fly = out != z
    assert np.all((out[fly] > 400) & (out[fly] < 600))
    assert 0.2 < drop[:, 39:41].mean() < 0.4  # edge_invalid_prob = 0.3


def _depth_edges_reference(z, jump_mm=10.0, jump_rel=0.02):
    """depth_edges as first written: edge-padded copy, four full-image passes."""
    P = np.pad(z, 1, mode="edge")
    H, W = z.shape
    best, other = np.zeros_like(z), z.copy()
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = P[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        step = np.where((nb > 0) & (z > 0), np.abs(nb - z), 0.0)
        take = step > best
        best, other = np.where(take, step, best), np.where(take, nb, other)
    return best > np.maximum(jump_mm, jump_rel * z), other.astype(np.float32)


def test_depth_edges_equal_the_padded_reference():
    rng = np.random.default_rng(4)
    z = rng.uniform(300, 900, (37, 53)).astype(np.float32)
    z[rng.random(z.shape) < 0.2] = 0.0
    z[:, 20:] = np.round(z[:, 20:] / 50) * 50  # plateaus: ties between neighbours
    edge, other = d415_invalid.depth_edges(z)
    ref_edge, ref_other = _depth_edges_reference(z)
    np.testing.assert_array_equal(edge, ref_edge)
    np.testing.assert_array_equal(other, ref_other)


def test_box_muller_normals_and_random_pixels_have_the_right_distribution():
    rng = np.random.default_rng(5)
    n = d415_noise.standard_normal_f32(rng, (999, 1001))  # odd count: half of a pair unused
    assert n.dtype == np.float32 and n.shape == (999, 1001)
    x = n.ravel().astype(np.float64)
    assert abs(x.mean()) < 0.005 and abs(x.std() - 1) < 0.005 and abs(np.mean(x ** 4) - 3) < 0.05
    np.testing.assert_allclose(np.percentile(x, [2.5, 16, 50, 84, 97.5]), [-1.96, -0.994, 0.0, 0.994, 1.96], atol=0.02)
    # neighbours (cos and sin halves) are uncorrelated
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.005 and abs(np.corrcoef(x[: x.size // 2], x[x.size // 2: 2 * (x.size // 2)])[0, 1]) < 0.005
    m = d415_invalid.random_pixels(rng, (1000, 1000), 0.002)
    assert abs(m.sum() - 2000) < 5 * np.sqrt(2000)
    assert not d415_invalid.random_pixels(rng, (10, 10), 0.0).any() and d415_invalid.random_pixels(rng, (10, 10), 1.0).all()


def test_capture_combines_masks_and_disabled_noise_gives_exact_depth():
    cam = d415.d415()
    scene = scene_of(((-1500, -1500, 700), (1500, 1500, 710)), ((-40, -40, 450), (40, 40, 500)))
    depth, normals = render(scene, cam)
    vis = visible_fn_of(scene)
    exact, valid = d415.capture_depth(depth, normals, None, cam, vis, np.random.default_rng(0), dict(enabled=False))
    geo = d415_invalid.invalid_masks(depth, normals, cam, vis, None)
    expected = (depth > 0) & ~(geo["range"] | geo["fov_band"] | geo["occlusion"] | geo["grazing"])
    np.testing.assert_array_equal(valid, expected)
    np.testing.assert_array_equal(exact[valid], depth[valid])
    assert np.all(exact[~valid] == 0)
    noisy, valid_n = d415.capture_depth(depth, normals, None, cam, vis, np.random.default_rng(0))
    assert (valid_n & ~valid).sum() == 0  # noise only removes pixels
    assert 0.95 * valid.sum() < valid_n.sum() < valid.sum()
    edge, _ = d415_invalid.depth_edges(depth)
    both = valid & valid_n & ~edge
    err = noisy[both] - depth[both]
    assert 0.3 < np.sqrt(np.mean(err ** 2)) < 3.0 and np.all(noisy[~valid_n] == 0)
    assert (valid & edge & valid_n & (np.abs(noisy - depth) > 20)).any()  # flying pixels at the box edge
    # a glossy material under a light at the camera loses the pixels around the mirror point
    material = np.ones(depth.shape, np.int64)
    cfg = dict(material_specularity=(0.0, 1.0))
    _, valid_s = d415.capture_depth(depth, normals, material, cam, vis, np.random.default_rng(0), cfg,
                                 light_pos_cam=np.zeros(3))
    _, valid_m = d415.capture_depth(depth, normals, material * 0, cam, vis, np.random.default_rng(0), cfg,
                                 light_pos_cam=np.zeros(3))
    c = (int(round(cam.depth.cy)), int(round(cam.depth.cx)))
    assert valid_m[c] and not valid_s[c] and (valid_m.sum() - valid_s.sum()) > 100


def test_determinism_for_a_fixed_seed():
    cam = d415.d415(424, 240)
    z, n = tilted_plane(cam, np.radians(60))
    z[100:140, 150:200] -= 80.0  # a step for flying pixels
    a = d415.capture_depth(z, n, None, cam, None, np.random.default_rng(11))
    b = d415.capture_depth(z, n, None, cam, None, np.random.default_rng(11))
    c = d415.capture_depth(z, n, None, cam, None, np.random.default_rng(12))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    assert np.array_equal(d415_noise.apply_depth_noise(z, cam, None, dict(enabled=False)), z)


def test_bad_inputs_raise_clear_errors():
    cam = d415.d415()
    with pytest.raises(d415_noise.CameraError, match="does not match the depth mode"):
        d415_noise.apply_depth_noise(np.zeros((10, 10)), cam, np.random.default_rng(0))
    with pytest.raises(d415_noise.CameraError, match="unknown noise config key"):
        d415_noise.apply_depth_noise(np.zeros((360, 640)), cam, np.random.default_rng(0), dict(sigma=1.0))
    with pytest.raises(d415_noise.CameraError, match="np.random.Generator"):
        d415.capture_depth(np.zeros((360, 640)), None, None, cam, None, 0)
    with pytest.raises(d415_noise.CameraError, match="normals_cam must have shape"):
        d415_invalid.incidence_angle(np.zeros((360, 640)), np.zeros((360, 640)), cam)


# ----------------------------------------------------------------------------- alignment


def same_streams(cam, **extr):
    return dataclasses.replace(cam, colour=cam.depth, colour_translation_mm=extr.get("t", (0.0, 0.0, 0.0)),
                               colour_rotvec_rad=(0.0, 0.0, 0.0))


def test_align_identity_is_identity():
    cam = same_streams(d415.d415())
    rng = np.random.default_rng(13)
    z = rng.uniform(300, 900, (360, 640)).astype(np.float32)
    z[rng.random(z.shape) < 0.1] = 0
    out, valid = d415.align_depth_to_colour(z, cam)
    np.testing.assert_array_equal(valid, z > 0)
    np.testing.assert_allclose(out, z, rtol=1e-6)


@pytest.mark.parametrize("t_mm,z_mm", [(20.0, 470.0), (15.1, 520.0)])
def test_align_pure_x_offset_shifts_by_fx_t_over_z(t_mm, z_mm):
    cam = same_streams(d415.d415(), t=(t_mm, 0.0, 0.0))
    z = np.zeros((360, 640), np.float32)
    z[100:200, 200:400] = z_mm
    out, valid = d415.align_depth_to_colour(z, cam)
    shift = cam.depth.fx * t_mm / z_mm
    cols = np.nonzero(valid.any(0))[0]
    rows = np.nonzero(valid.any(1))[0]
    # the patch covers [199.5, 399.5] + shift: colour pixel centres inside it
    assert cols.min() == int(np.ceil(199.5 + shift)) and cols.max() == int(np.ceil(399.5 + shift)) - 1
    assert (rows.min(), rows.max()) == (100, 199)
    assert valid[100:200, cols.min():cols.max() + 1].all()
    np.testing.assert_allclose(out[valid], z_mm, rtol=1e-6)


def test_align_no_pinholes_under_magnification_and_nearest_wins():
    base = d415.d415()
    cam = dataclasses.replace(base, colour=dataclasses.replace(base.depth, fx=base.depth.fx * 1.7, fy=base.depth.fy * 1.7))
    z = np.full((360, 640), 600.0, np.float32)
    out, valid = d415.align_depth_to_colour(z, cam)
    assert valid.all()  # 1.7x magnification, no pinholes
    z[150:210, 300:340] = 400.0  # a nearer patch
    out, valid = d415.align_depth_to_colour(z, cam)
    P = deproject_depth(z, cam.K_depth)[180, 320] @ cam.T_colour_depth[:3, :3].T + cam.T_colour_depth[:3, 3]
    uc, vc = P[0] / P[2] * cam.colour.fx + cam.colour.cx, P[1] / P[2] * cam.colour.fy + cam.colour.cy
    c = (int(round(vc)), int(round(uc)))
    assert out[c] == pytest.approx(P[2], abs=0.5)  # the nearer surface wins the z-buffer
    # the only holes: background the colour camera sees past the patch's -u side (it sits at -x,
    # the nearer patch moves right by more), fx_c * t * (1/z_near - 1/z_far) pixels wide
    row = c[0]
    holes = np.nonzero(~valid[row])[0]
    patch = np.nonzero(np.abs(out[row] - 400) < 5)[0]
    assert holes.size and holes.max() == patch.min() - 1 and np.all(np.diff(holes) == 1)
    assert holes.size == pytest.approx(cam.colour.fx * 15.1 * (1 / 400 - 1 / 600), abs=1.5)
    patch_rows = np.nonzero((np.abs(out - 400) < 5).any(1))[0]
    hole_rows = np.nonzero((~valid).any(1))[0]
    assert set(hole_rows) <= set(patch_rows)
    # the default D415 colour extrinsics: the point map is the depth points moved into the colour frame
    cam = d415.d415()
    z = np.full((360, 640), 550.0, np.float32)
    out, valid = d415.align_depth_to_colour(z, cam)
    xyz = d415.colour_point_map(out, cam)
    T = cam.T_depth_colour
    back = xyz[valid] @ T[:3, :3].T + T[:3, 3]
    assert valid.mean() > 0.9
    np.testing.assert_allclose(back[:, 2], 550.0, atol=0.6)  # back on the depth plane (up to a pixel footprint)


def test_align_librealsense_rounding_spreads_each_pixel_over_2x2():
    # librealsense maps corners (u -+ 0.5) and rounds with int(x + 0.5) inclusive: with identity
    # extrinsics (colour principal point shifted by +0.25 px, away from the rounding ties) every
    # depth pixel lands on colour pixels u..u+1, v..v+1 (nearest kept)
    cam = same_streams(d415.d415(424, 240))
    cam = dataclasses.replace(cam, colour=dataclasses.replace(cam.depth, cx=cam.depth.cx + 0.25, cy=cam.depth.cy + 0.25))
    z = np.random.default_rng(14).uniform(300, 900, (240, 424)).astype(np.float32)
    out, valid = d415.align_depth_to_colour(z, cam, footprint="librealsense")
    expected = np.minimum(np.minimum(z[1:, 1:], z[:-1, 1:]), np.minimum(z[1:, :-1], z[:-1, :-1]))
    np.testing.assert_allclose(out[1:-1, 1:-1], expected[:-1, :-1], rtol=1e-6)
    assert valid[1:-1, 1:-1].all()
    with pytest.raises(d415_noise.CameraError, match="footprint"):
        d415.align_depth_to_colour(z, cam, footprint="nearest")
