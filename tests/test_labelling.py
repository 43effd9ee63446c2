"""Automatic labelling (mreg.data.labelling): the per-pixel surface test and its clean-up."""

import numpy as np
import pytest

from mreg.data.labelling import clean_mask, detrend_offsets, label_from_mesh, label_from_surface, mask_iou


def _plane_scene(z0=500.0, H=90, W=120, f=460.0, bump_mm=0.0, noise_mm=0.0, seed=0):
    """Point map of a fronto-parallel plane at z0 with a raised square patch; probe points on the plane."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = np.full((H, W), z0)
    patch = (np.abs(u - 80) < 12) & (np.abs(v - 45) < 12)
    z = z - bump_mm * patch + noise_mm * rng.standard_normal((H, W))  # the patch stands towards the camera
    xyz = np.stack([(u - W / 2) / f * z, (v - H / 2) / f * z, z], -1).astype(np.float32)
    valid = np.ones((H, W), bool)
    g = np.arange(-40.0, 40.0, 1.0) * z0 / 460.0
    gx, gy = np.meshgrid(g, g)
    P = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0)], 1)
    N = np.tile([0.0, 0.0, -1.0], (len(P), 1))
    return xyz, valid, P, N, patch


def test_mask_iou_counts_valid_pixels_only():
    a = np.zeros((4, 4), bool)
    a[:2] = True
    b = np.zeros((4, 4), bool)
    b[:1] = True
    assert mask_iou(a, b) == 0.5
    valid = np.ones((4, 4), bool)
    valid[1] = False
    assert mask_iou(a, b, valid) == 1.0
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def test_clean_mask_keeps_a_clean_label_unchanged():
    v, u = np.mgrid[0:60, 0:80]
    disc = (u - 40) ** 2 + (v - 30) ** 2 < 15**2
    out = clean_mask(disc, min_component_px=50, fill=np.ones_like(disc))
    np.testing.assert_array_equal(out, disc)


def test_clean_mask_drops_specks_and_fills_only_allowed_holes():
    v, u = np.mgrid[0:60, 0:80]
    disc = (u - 40) ** 2 + (v - 30) ** 2 < 15**2
    noisy = disc.copy()
    noisy[28:32, 38:42] = False  # a hole inside the bone
    noisy[25:27, 30:32] = False  # another one, not allowed to fill
    noisy[2:4, 2:4] = True  # a speck on the wound wall
    fill = np.ones_like(disc)
    fill[25:27, 30:32] = False
    out = clean_mask(noisy, min_component_px=20, fill=fill)
    assert not out[2:4, 2:4].any()
    assert out[28:32, 38:42].all()
    assert not out[25:27, 30:32].any()
    assert (out ^ disc).sum() == 4


def test_detrend_offsets_removes_a_plane_and_keeps_a_bump():
    rng = np.random.default_rng(0)
    rows, cols = np.mgrid[0:50, 0:80]
    rows, cols = rows.ravel(), cols.ravel()
    bump = ((rows - 25) ** 2 + (cols - 40) ** 2 < 36).astype(float) * 2.0
    s = 0.3 + 0.6 * cols / 80 - 0.4 * rows / 80 + bump + 0.05 * rng.standard_normal(rows.size)
    r = detrend_offsets(s, rows, cols, 80)
    assert np.abs(np.median(r[bump == 0])) < 0.02
    assert np.std(r[bump == 0]) < 0.07
    assert np.all(np.abs(r[bump > 0] - 2.0) < 0.25)


def test_polynomial_detrend_follows_a_ripple_of_millimetres_and_keeps_tissue_on_the_bone():
    rng = np.random.default_rng(1)
    rows, cols = np.mgrid[0:60, 0:90]
    rows, cols = rows.ravel(), cols.ravel()
    u, v = cols / 90.0, rows / 60.0
    ripple = 2.5 * np.sin(1.4 * np.pi * u + 0.5) * np.cos(0.9 * np.pi * v)  # +-2.5 mm, under a period across the bone
    patch = ((rows - 20) ** 2 + (cols - 60) ** 2 < 25).astype(float) * 2.0  # tissue 2 mm thick
    s = ripple + patch + 0.05 * rng.standard_normal(rows.size)
    plane = detrend_offsets(s, rows, cols, 90)
    poly = detrend_offsets(s, rows, cols, 90, degree=4)
    bone = patch == 0
    assert np.std(plane[bone]) > 1.0  # a plane cannot follow the ripple
    assert np.percentile(np.abs(poly[bone]), 95) < 0.5  # the polynomial does
    assert np.median(poly[patch > 0]) > 1.5  # and the tissue stays above the bone
    np.testing.assert_array_equal(detrend_offsets(s, rows, cols, 90, degree=1), plane)


def test_surface_test_rejects_tissue_on_the_bone_and_keeps_the_bone():
    xyz, valid, P, N, patch = _plane_scene(bump_mm=2.0, noise_mm=0.3)
    m = label_from_surface(xyz, valid, P, 3.0, surface_normals=N, outside_mm=0.5, inside_mm=3.0, min_normal_cos=0.7,
                           smooth_px=7, noise_mm_at_500=0.45, detrend=True, fill_outside_mm=1.0, min_component_px=50)
    inner = np.zeros_like(patch)
    inner[40:50, 75:85] = True
    assert not m[inner].any()  # the raised patch's middle is not bone
    bone = ~patch
    bone[:, :22] = bone[:, -22:] = False  # the probe surface covers the middle of the image
    bone[:8] = bone[-8:] = False
    edge = np.zeros_like(patch)
    edge[30:61, 65:96] = True  # the window straddles the patch's edge
    assert m[bone & ~edge].mean() > 0.99


def test_gate_widens_with_range_as_z_squared():
    for z0, expected in ((300.0, False), (900.0, True)):
        xyz, valid, P, N, patch = _plane_scene(z0=z0, bump_mm=1.0)
        m = label_from_surface(xyz, valid, P, 3.0 * z0 / 500, surface_normals=N, outside_mm=0.5, inside_mm=3.0,
                               smooth_px=3, noise_mm_at_500=0.45)
        # 1 mm above the surface: outside the 0.5 mm gate at 300 mm, inside 0.45 (900/500)^2 = 1.46 mm at 900 mm
        assert bool(m[40:50, 75:85].all()) is expected
        assert m[40:50, 40:50].all()


def _plane_mesh(z0, half_mm=60.0, n=8, flip=False):
    """A square plane mesh at z = z0 (camera frame) made of n x n quads; ``flip`` reverses the winding."""
    g = np.linspace(-half_mm, half_mm, n + 1)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z0)], 1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + n + 1, i.ravel() + n + 2
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return V, (F[:, ::-1] if flip else F)


def test_mesh_test_equals_the_probe_surface_test_on_the_same_plane():
    """The exact closest point on a plane mesh gives the same offsets and normals as dense probe points on it."""
    xyz, valid, P, N, patch = _plane_scene(bump_mm=2.0, noise_mm=0.3)
    gates = dict(outside_mm=0.5, inside_mm=3.0, min_normal_cos=0.7, smooth_px=7, noise_mm_at_500=0.45, detrend=True,
                 fill_outside_mm=1.0, min_component_px=50)
    half = 40.0 * 500.0 / 460.0  # the probe grid's extent
    m_probe = label_from_surface(xyz, valid, P, 3.0, surface_normals=N, **gates)
    for flip in (False, True):  # the normal is turned to the camera whatever the winding
        V, F = _plane_mesh(0.0, half_mm=half - 0.5, flip=flip)
        T = np.eye(4)
        T[2, 3] = 500.0  # mesh frame -> camera frame
        m_mesh = label_from_mesh(xyz, valid, V, F, T, 3.0, **gates)
        assert not m_mesh[40:50, 75:85].any()
        # identical away from the edges of the two surfaces (the probe grid's and the mesh's extents differ)
        np.testing.assert_array_equal(m_mesh[14:76, 28:92], m_probe[14:76, 28:92])
        assert m_mesh[14:76, 28:92].sum() > 2500


def _incision_scene(lift_mm, window_mm=12.0, seed=0):
    """A curved bone surface seen through a round incision; outside it the tissue stands ``lift_mm`` above
    the bone, the wound wall a 2 mm ramp at the rim. Returns (xyz, valid, probe points over the whole
    surface, as a probe scan at full exposure: the true placement)."""
    rng = np.random.default_rng(seed)
    surf = lambda x, y: 500.0 + x**2 / 80 + y**2 / 30 + 2 * np.sin(x / 6) * np.cos(y / 7)  # noqa: E731
    g = np.arange(-28.0, 28.0, 0.6)
    X, Y = np.meshgrid(g, g)
    rr = np.hypot(X, Y)
    z = surf(X, Y) - lift_mm * np.clip((rr - window_mm) / 2.0, 0, 1) + 0.2 * rng.standard_normal(X.shape)
    xyz = np.stack([X, Y, z], -1).astype(np.float32)
    r, a = 25 * np.sqrt(rng.uniform(size=1500)), rng.uniform(0, 2 * np.pi, 1500)
    px, py = r * np.cos(a), r * np.sin(a)
    P = np.stack([px, py, surf(px, py)], 1) + 0.25 * rng.standard_normal((1500, 3))
    return xyz, rr < 27, P


def _misplace(P):
    """P moved by a calibration-like error (0.34 deg about the camera, 1.3 mm), and that transform."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians([0.2, -0.25, 0.1])).as_matrix()
    T[:3, 3] = [0.8, -0.6, 0.9]
    return P @ T[:3, :3].T + T[:3, 3]


def _alignment_error(P_true, P_c, T):
    return float(np.linalg.norm(P_c @ T[:3, :3].T + T[:3, 3] - P_true, axis=1).mean())


@pytest.mark.slow
def test_refine_alignment_recovers_a_calibration_error_on_a_fully_visible_surface():
    from mreg.data.labelling import refine_alignment

    xyz, valid, P = _incision_scene(lift_mm=0.0)
    P_c = _misplace(P)
    assert _alignment_error(P, P_c, np.eye(4)) > 2.0
    T, fitness, _ = refine_alignment(P_c, xyz, valid)
    assert _alignment_error(P, P_c, T) < 0.2 and fitness > 0.9


@pytest.mark.slow
def test_refine_alignment_is_not_pulled_onto_the_wound_wall_of_a_small_incision():
    # Most of the probe scan lies under tissue; the wound wall and skin around the small window
    # attract plain ICP (no prior, no normal gate, symmetric kernel); the robust alignment recovers the offset.
    from mreg.data.labelling import refine_alignment

    xyz, valid, P = _incision_scene(lift_mm=20.0)
    P_c = _misplace(P)
    T, _, _ = refine_alignment(P_c, xyz, valid)
    T_plain, _, _ = refine_alignment(P_c, xyz, valid, prior_rot_deg=None, min_normal_cos=0.0, behind_mm=None)
    assert _alignment_error(P, P_c, T) < 0.3
    assert _alignment_error(P, P_c, T_plain) > 0.8


@pytest.mark.slow
def test_refine_alignment_compiles_once_for_captures_of_similar_size():
    """Probe and depth points are padded to size buckets: a capture of another size in the same buckets
    reuses the compiled alignment."""
    from mreg.data import labelling

    xyz, valid, P = _incision_scene(lift_mm=0.0)
    labelling.refine_alignment(_misplace(P), xyz, valid)
    before = labelling._align_stages._cache_size()
    keep = np.random.default_rng(1).uniform(size=len(P)) < 0.9
    valid2 = valid.copy()
    valid2[:, :3] = False
    T, fitness, _ = labelling.refine_alignment(_misplace(P[keep]), xyz, valid2)
    assert labelling._align_stages._cache_size() == before
    assert _alignment_error(P[keep], _misplace(P[keep]), T) < 0.2 and fitness > 0.9


def _two_colour_scene(shift_px=(-2, 1), H=80, W=100, seed=0):
    """A bone-coloured disc on red tissue, each with a brightness texture and shading (a factor on all
    channels) and sensor noise; the true disc (H, W) bool and a depth label displaced by ``shift_px``
    (rows, columns)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    truth = (u - 50) ** 2 + (v - 40) ** 2 < 25**2
    shade = (0.6 + 0.4 * u / W) * (1.0 + 0.15 * rng.standard_normal((H, W)))
    albedo = np.where(truth[..., None], [215.0, 195.0, 145.0], [190.0, 75.0, 65.0])
    rgb = np.clip(albedo * shade[..., None] + 2.0 * rng.standard_normal((H, W, 3)), 0, 255).astype(np.uint8)
    depth_label = np.roll(truth, shift_px, axis=(0, 1))
    return rgb, truth, depth_label


def test_colour_refinement_snaps_a_displaced_depth_label_onto_the_colour_edge():
    from mreg.data.labelling import refine_with_colour

    rgb, truth, depth_label = _two_colour_scene()
    valid = np.ones_like(truth)
    refined = refine_with_colour(rgb, valid, depth_label, band_px=3)  # the label is 2.2 px off
    assert mask_iou(depth_label, truth) < 0.9
    assert mask_iou(refined, truth) > 0.98
    # only a band of band_px pixels about the depth label's edge may change
    from scipy import ndimage

    near_edge = ndimage.binary_dilation(depth_label, iterations=3) & ~ndimage.binary_erosion(depth_label, iterations=3)
    assert not (refined ^ depth_label)[~near_edge].any()


def test_colour_refinement_keeps_a_label_already_on_the_colour_edge():
    from mreg.data.labelling import refine_with_colour

    rgb, truth, _ = _two_colour_scene()
    refined = refine_with_colour(rgb, np.ones_like(truth), truth)
    assert (refined ^ truth).sum() <= 0.01 * truth.sum()


def test_colour_refinement_never_labels_pixels_without_valid_depth():
    from mreg.data.labelling import refine_with_colour

    rgb, truth, depth_label = _two_colour_scene()
    rng = np.random.default_rng(1)
    valid = rng.uniform(size=truth.shape) > 0.2
    valid[30:50, 60:80] = False  # a hole across the edge
    refined = refine_with_colour(rgb, valid, depth_label)
    assert not (refined & ~valid).any()
    assert mask_iou(refined, truth, valid) > mask_iou(depth_label, truth, valid) + 0.05
    assert not refine_with_colour(rgb, valid, np.zeros_like(truth)).any()


def test_depth_vote_is_plus_one_on_the_surface_and_minus_one_off_it():
    from mreg.data.labelling import depth_vote

    s = np.array([-5.0, -2.0, 0.0, 0.25, 0.3, 0.35, 0.4, 0.5, 2.0])
    v = depth_vote(s, 0.3, 3.0, ramp_mm=0.1)
    np.testing.assert_allclose(v, [-1.0, 1.0, 1.0, 0.5, 0.0, -0.5, -1.0, -1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(depth_vote(s, np.full(s.shape, 0.3), 3.0), v)  # a per-pixel gate


def test_surface_test_vote_is_each_pixels_own_offset():
    """On a noise-free plane with a patch 2 mm proud of it the vote is +1 on the bone and -1 on the patch,
    up to its very edge (the window-averaged mask blurs it); 0 where no probe point is within reach."""
    xyz, valid, P, N, patch = _plane_scene(bump_mm=2.0)
    gates = dict(outside_mm=0.5, inside_mm=3.0, min_normal_cos=0.0, smooth_px=7, detrend=False)
    m, vote = label_from_surface(xyz, valid, P, 3.0, surface_normals=N, return_vote=True, **gates)
    np.testing.assert_array_equal(m, label_from_surface(xyz, valid, P, 3.0, surface_normals=N, **gates))
    assert np.all(vote[patch] == -1.0)
    covered = np.zeros_like(patch)
    covered[8:-8, 22:-22] = True  # the probe grid's extent
    assert np.all(vote[covered & ~patch] == 1.0)
    assert np.all(vote[:, :10] == 0.0)  # beyond the probe surface's reach
    from scipy import ndimage

    rim = ndimage.binary_dilation(patch, iterations=2) & ~patch  # bone within 2 px of the patch
    assert not m[rim].all()  # the window-averaged mask loses some of the bone next to the patch; the vote does not
    with pytest.raises(ValueError, match="surface_normals"):
        label_from_surface(xyz, valid, P, 3.0, return_vote=True)
    # a patch 0.55 mm proud: halfway down the 0.1 mm ramp above the 0.5 mm gate
    xyz, valid, P, N, patch = _plane_scene(bump_mm=0.55)
    _, vote = label_from_surface(xyz, valid, P, 3.0, surface_normals=N, return_vote=True, **gates)
    np.testing.assert_allclose(vote[patch], -0.5, atol=1e-3)


def test_depth_vote_moves_an_edge_the_colour_does_not_show():
    """Uniform colour, a depth label 1.6 px too wide (a window's blur): without the vote the cut keeps it,
    with each pixel's own vote it lands on the true edge; a vote of zeros changes nothing."""
    from mreg.data.labelling import refine_with_colour

    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:80, 0:100]
    r = np.hypot(u - 50.0, v - 40.0)
    truth, depth_label = r < 20.0, r < 21.6
    rgb = np.clip(180.0 + 2.0 * rng.standard_normal((80, 100, 3)), 0, 255).astype(np.uint8)
    valid = np.ones_like(truth)
    vote = np.where(truth, 1.0, -1.0).astype(np.float32)
    plain = refine_with_colour(rgb, valid, depth_label)
    assert mask_iou(plain, truth) < 0.9
    voted = refine_with_colour(rgb, valid, depth_label, depth_vote=vote, depth_weight=8.0)
    assert mask_iou(voted, truth) > 0.98
    zero = refine_with_colour(rgb, valid, depth_label, depth_vote=np.zeros_like(vote), depth_weight=8.0)
    np.testing.assert_array_equal(zero, plain)


def _incision_frame():
    """_incision_scene as a frame record (identity tracker readings and calibration) with an RGB
    image: bone colour in the incision's window, tissue red around it."""
    xyz, valid, P = _incision_scene(lift_mm=20.0)
    rr = np.hypot(xyz[..., 0], xyz[..., 1])
    rgb = np.where((rr < 12.0)[..., None], [215, 195, 145], [190, 75, 65]).astype(np.uint8)
    frame = {"xyz": xyz, "valid": valid, "rgb": rgb, "T_tracker_camMarker": np.eye(4), "T_tracker_femurMarker": np.eye(4)}
    return frame, P


def test_auto_label_without_colour_refinement_is_the_depth_test():
    from mreg.data.labelling import auto_label, refine_alignment, refine_with_colour
    from mreg.geometry.normals import point_cloud_normals_towards

    frame, P = _incision_frame()
    off = auto_label(frame, P, np.eye(4), colour_refine=False)
    T, _, _ = refine_alignment(P, frame["xyz"], frame["valid"])
    P_aligned = P @ T[:3, :3].T + T[:3, 3]
    depth_only = label_from_surface(frame["xyz"], frame["valid"], P_aligned, 3.0, surface_normals=point_cloud_normals_towards(P_aligned),
                                    outside_mm=0.5, inside_mm=3.0, min_normal_cos=0.7, smooth_px=7, noise_mm_at_500=0.45,
                                    detrend=True, fill_outside_mm=2.5, min_component_px=50)
    np.testing.assert_array_equal(off.mask, depth_only)
    np.testing.assert_array_equal(auto_label(frame, P, np.eye(4)).mask, depth_only)  # off by default
    on = auto_label(frame, P, np.eye(4), colour_refine=True, colour_band_px=2)
    np.testing.assert_array_equal(on.mask, refine_with_colour(frame["rgb"], frame["valid"], depth_only, band_px=2))
    assert on.n_labelled == int(on.mask.sum())
    # with the depth vote: the cut gets the depth test's own per-pixel vote, which the result carries
    _, vote = label_from_surface(frame["xyz"], frame["valid"], P_aligned, 3.0, surface_normals=point_cloud_normals_towards(P_aligned),
                                 outside_mm=0.5, inside_mm=3.0, min_normal_cos=0.7, smooth_px=7, noise_mm_at_500=0.45,
                                 detrend=True, fill_outside_mm=2.5, min_component_px=50, return_vote=True)
    voted = auto_label(frame, P, np.eye(4), colour_refine=True, colour_band_px=2, colour_depth_weight=4.0)
    np.testing.assert_array_equal(voted.depth_vote, vote)
    np.testing.assert_array_equal(voted.mask, refine_with_colour(frame["rgb"], frame["valid"], depth_only, band_px=2,
                                                                 depth_vote=vote, depth_weight=4.0))


def test_label_kwargs_passes_the_colour_keys():
    from mreg.data.labelling import COLOUR_KEYS, label_kwargs

    cfg = {"colour_refine": True, "colour_band_px": 2, "colour_prior_per_px": 3.0, "colour_edge_weight": 5.0,
           "colour_edge_beta": 2.0, "colour_depth_weight": 4.0, "min_valid_fraction": 0.05}
    kw = label_kwargs(cfg)
    assert set(kw) == set(COLOUR_KEYS)
    assert kw["colour_band_px"] == 2


def test_mean_point_map_averages_valid_frames_and_needs_a_quorum():
    from mreg.data.labelling import averaged_frame, mean_point_map

    xyz = np.zeros((4, 2, 3, 3), np.float32)
    valid = np.zeros((4, 2, 3), bool)
    xyz[:, 0, 0] = [[1, 2, 3], [3, 2, 1], [5, 5, 5], [100, 100, 100]]
    valid[:, 0, 0] = [True, True, True, False]  # the invalid frame's value is ignored
    xyz[:2, 0, 1] = 7.0
    valid[:2, 0, 1] = True  # in 2 of 4 frames: enough at min_fraction 0.5, not at 0.75
    valid[0, 1, 2] = True  # in 1 of 4: never
    mean, ok = mean_point_map(xyz, valid)
    np.testing.assert_allclose(mean[0, 0], [3, 3, 3])
    np.testing.assert_allclose(mean[0, 1], [7, 7, 7])
    assert ok.tolist() == [[True, True, False], [False, False, False]]
    assert not mean[~ok].any()
    _, ok75 = mean_point_map(xyz, valid, min_fraction=0.75)
    assert ok75.tolist() == [[True, False, False], [False, False, False]]
    frames = [dict(xyz=x, valid=v, rgb=np.full((2, 3, 3), i, np.uint8)) for i, (x, v) in enumerate(zip(xyz, valid))]
    f = averaged_frame(frames)
    np.testing.assert_array_equal(f["xyz"], mean)
    np.testing.assert_array_equal(f["rgb"], frames[0]["rgb"])
    assert averaged_frame(frames[:1]) is frames[0]
    with pytest.raises(ValueError, match="mean_point_map"):
        mean_point_map(xyz[..., :2], valid)


def test_more_probe_points_per_pixel_beat_a_sparse_scans_normal_noise():
    """surface_k > 1: the weighted mean of several tangent planes; a sparse scan with tilted normals hurts k = 1 more."""
    xyz, valid, P, N, patch = _plane_scene(bump_mm=1.0)
    sparse = np.zeros((80, 80), bool)
    sparse[::3, ::3] = True  # a sparse scan: probe points 3.3 mm apart
    P, N = P[sparse.ravel()], N[sparse.ravel()]
    rng = np.random.default_rng(1)
    tilt = np.radians(6.0) * rng.standard_normal((len(P), 2))
    N_noisy = np.concatenate([tilt, -np.ones((len(P), 1))], 1)
    N_noisy /= np.linalg.norm(N_noisy, axis=1, keepdims=True)
    gates = dict(outside_mm=0.2, inside_mm=0.2, min_normal_cos=0.7, smooth_px=1)
    core = np.zeros_like(patch)
    core[15:75, 30:90] = True
    bone = core & ~patch
    exact = [label_from_surface(xyz, valid, P, 4.0, surface_normals=N, surface_k=k, **gates) for k in (1, 6)]
    np.testing.assert_array_equal(exact[0], exact[1])  # exact normals on a plane: offsets are 0 either way
    assert exact[0][bone].all() and not exact[0][patch].any()
    one, six = (label_from_surface(xyz, valid, P, 4.0, surface_normals=N_noisy, surface_k=k, **gates) for k in (1, 6))
    assert one[bone].mean() < 0.9  # a 6 deg tilt 2 mm away is a 0.2 mm offset (measured 0.87)
    assert six[bone].mean() > 0.92 and six[bone].mean() > one[bone].mean() + 0.05  # (measured 0.945)
    assert not six[patch].any()  # tissue 1 mm above the bone stays out
