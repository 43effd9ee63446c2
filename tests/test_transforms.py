"""Augmentation transforms: involutions, re-projection consistency, jit/vmap equality."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from mreg.geometry.camera import deproject_depth, intrinsics_matrix, project
from mreg.data import transforms

H_IMG, W_IMG = 120, 200  # small "full image"
K = intrinsics_matrix(150.3, 149.7, 101.4, 58.6)  # fx != fy on purpose
# augment settings (every key the functions need; the training configs hold their own)
SEG_AUG = dict(crop_size=128, hflip_prob=0.5, vflip_prob=0.5, rot_ks=(0, 1, 3), scale_min=0.9, scale_max=1.1)
JITTER = dict(brightness=0.15, contrast=0.2, saturation=0.3)
LOC_AUG = dict(hflip_prob=0.5, vflip_prob=0.5, **JITTER, shift_px=0.0, scale_min=1.0, scale_max=1.0,
               rot_deg=0.0)  # flips and photometric jitter, no warp


def _scene(seed=0, h=H_IMG, w=W_IMG):
    """Smooth random depth (mm) with holes -> point map sample (rgb, label, centre included)."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    depth = 450.0 + 40 * np.sin(u / 23.0 + rng.uniform(0, 6)) + 30 * np.cos(v / 17.0 + rng.uniform(0, 6))
    depth += 10 * np.sin((u + v) / 9.0)
    valid = rng.uniform(size=(h, w)) > 0.15
    depth = np.where(valid, depth, 0.0)
    xyz = deproject_depth(depth, K).astype(np.float32)
    xyz[~valid] = 0.0
    label = np.zeros((h, w), np.uint8)
    label[30:70, 60:120] = 1
    label[80:100, 20:50] = 2
    rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return {"xyz": jnp.asarray(xyz), "valid": jnp.asarray(valid), "label": jnp.asarray(label),
            "rgb": jnp.asarray(rgb), "centre": jnp.array([50.0, 90.0], jnp.float32)}


def _reprojection_error(sample, Kt):
    """Max |project(xyz) - own pixel| over valid pixels, float64."""
    xyz = np.asarray(sample["xyz"], np.float64)
    valid = np.asarray(sample["valid"])
    uv = project(xyz, Kt)
    h, w = valid.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    err = np.hypot(uv[..., 0] - u, uv[..., 1] - v)
    return float(err[valid].max())


def _assert_tree_equal(a, b):
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_full_image_projects_onto_itself():
    s = _scene()
    assert _reprojection_error(s, K) < 1e-3


@pytest.mark.parametrize("mode", ["clamp", "pad"])
def test_crop_keeps_projection_with_shifted_principal_point(mode):
    s = _scene()
    c = transforms.crop(s, jnp.array([40.3, 70.6]), 64, mode=mode)
    assert c["xyz"].shape == (64, 64, 3)
    np.testing.assert_array_equal(np.asarray(c["origin"]), [40 - 32, 71 - 32])
    Kc = transforms.transformed_intrinsics(K, c["origin"], 64, "identity")
    assert _reprojection_error(c, Kc) < 1e-3
    np.testing.assert_allclose(np.asarray(c["centre"]), [50 - 8, 90 - 39])
    np.testing.assert_array_equal(np.asarray(c["label"]), np.asarray(s["label"])[8:72, 39:103])


def test_crop_clamp_and_pad_at_border():
    s = _scene()
    cl = transforms.crop(s, jnp.array([2.0, 195.0]), 32, mode="clamp")
    np.testing.assert_array_equal(np.asarray(cl["origin"]), [0, W_IMG - 32])
    np.testing.assert_array_equal(np.asarray(cl["xyz"]), np.asarray(s["xyz"])[:32, -32:])
    pd = transforms.crop(s, jnp.array([2.0, 195.0]), 32, mode="pad")
    np.testing.assert_array_equal(np.asarray(pd["origin"]), [2 - 16, 195 - 16])
    # rows above the image and columns right of it are invalid zeros
    assert not np.asarray(pd["valid"])[:14].any() and not np.asarray(pd["valid"])[:, 21:].any()
    assert np.all(np.asarray(pd["xyz"])[:14] == 0) and np.all(np.asarray(pd["label"])[:, 21:] == 0)
    np.testing.assert_array_equal(np.asarray(pd["xyz"])[14:, :21], np.asarray(s["xyz"])[:18, 179:])
    Kc = transforms.transformed_intrinsics(K, pd["origin"], 32, "identity")
    assert _reprojection_error(pd, Kc) < 1e-3
    with pytest.raises(transforms.TransformError, match="larger than image"):
        transforms.crop(s, jnp.array([0.0, 0.0]), 500)


@pytest.mark.slow
def test_label_centre():
    s = _scene()
    c, ok = transforms.label_centre(s["label"], s["valid"])
    m = (np.asarray(s["label"]) == 1) & np.asarray(s["valid"])
    r, col = np.nonzero(m)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(c), [r.mean(), col.mean()], rtol=1e-5)
    c0, ok0 = transforms.label_centre(jnp.zeros((10, 20), jnp.uint8), jnp.ones((10, 20), bool))
    assert not bool(ok0)
    np.testing.assert_allclose(np.asarray(c0), [4.5, 9.5])
    # float masks work too
    c2, _ = transforms.label_centre(jnp.asarray(m, jnp.float32), jnp.ones_like(s["valid"]))
    np.testing.assert_allclose(np.asarray(c2), np.asarray(c), rtol=1e-5)


@pytest.mark.slow
def test_random_crop_is_a_window_with_origin():
    s = _scene()
    w = transforms.crop(s, jnp.array([60.0, 100.0]), 80)
    rc = transforms.random_crop(w, jax.random.PRNGKey(3), 48)
    o = np.asarray(rc["origin"])
    xyz = np.asarray(s["xyz"])
    np.testing.assert_array_equal(np.asarray(rc["xyz"]), xyz[o[0]:o[0] + 48, o[1]:o[1] + 48])
    Kc = transforms.transformed_intrinsics(K, o, 48, "identity")
    assert _reprojection_error(rc, Kc) < 1e-3
    # different keys give different windows, all inside
    origins = {tuple(np.asarray(transforms.random_crop(w, jax.random.PRNGKey(i), 48)["origin"])) for i in range(12)}
    assert len(origins) > 3
    for r, c in origins:
        assert 20 <= r <= 20 + 32 and 60 <= c <= 60 + 32


def _crop(seed=0, size=64, hw=None):
    s = _scene(seed)
    if hw is None:
        return transforms.crop(s, jnp.array([55.0, 97.0]), size)
    # non-square window: crop a square then slice
    c = transforms.crop(s, jnp.array([55.0, 97.0]), size)
    return {k: (v[:hw[0], :hw[1]] if getattr(v, "ndim", 0) >= 2 else v) for k, v in c.items()}


@pytest.mark.parametrize("name,fn,n", [("hflip", transforms.hflip, 2), ("vflip", transforms.vflip, 2),
                                        ("rot90", lambda s: transforms.rot90(s, 1), 4),
                                        ("rot270", lambda s: transforms.rot90(s, -1), 4),
                                        ("rot180", lambda s: transforms.rot90(s, 2), 2)])
def test_transform_power_is_identity(name, fn, n):
    c = _crop()
    out = c
    for i in range(n):
        out = fn(out)
        if i < n - 1:
            assert not np.array_equal(np.asarray(out["xyz"]), np.asarray(c["xyz"]))
    _assert_tree_equal(out, c)


def test_scale_inverse_is_identity_up_to_rounding():
    c = _crop()
    out = transforms.scale_jitter(transforms.scale_jitter(c, 1.07), 1.0 / 1.07)
    np.testing.assert_allclose(np.asarray(out["xyz"]), np.asarray(c["xyz"]), rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("hw", [None, (64, 40)])
@pytest.mark.parametrize("transform", ["hflip", "vflip", "rot90", "rot270", "rot180",
                                       ("hflip", "rot90"), ("rot270", "vflip", "hflip")])
def test_transformed_points_reproject_onto_their_pixels(transform, hw):
    c = _crop(hw=hw)
    fns = {"hflip": transforms.hflip, "vflip": transforms.vflip, "rot90": lambda s: transforms.rot90(s, 1),
           "rot270": lambda s: transforms.rot90(s, -1), "rot180": lambda s: transforms.rot90(s, 2)}
    names = [transform] if isinstance(transform, str) else list(transform)
    out = c
    for t in names:
        out = fns[t](out)
    size = c["valid"].shape
    Kt = transforms.transformed_intrinsics(K, c["origin"], size, names)
    assert _reprojection_error(out, Kt) < 1e-3
    # without the transform the same K is badly wrong (the test can fail)
    Kc = transforms.transformed_intrinsics(K, c["origin"], size, "identity")
    if out["valid"].shape == size:
        assert _reprojection_error(out, Kc) > 1.0


def test_hflip_principal_point_formula():
    cxy = transforms.transformed_principal_point(K, (10, 20), (64, 48), "hflip")
    np.testing.assert_allclose(cxy, [48 - 1 - (K[0, 2] - 20), K[1, 2] - 10])
    Kr = transforms.transformed_intrinsics(K, (10, 20), (64, 48), "rot90")
    np.testing.assert_allclose([Kr[0, 0], Kr[1, 1]], [K[1, 1], K[0, 0]])


def test_rot90_without_focal_swap_is_off_by_focal_ratio_only():
    c = _crop()
    out = transforms.rot90(c, 1)
    Kt = transforms.transformed_intrinsics(K, c["origin"], 64, "rot90")
    Knoswap = Kt.copy()
    Knoswap[0, 0], Knoswap[1, 1] = K[0, 0], K[1, 1]
    err = _reprojection_error(out, Knoswap)
    # |fx - fy| / f * max |u - cx| over the crop: the documented bound
    bound = abs(K[0, 0] - K[1, 1]) / min(K[0, 0], K[1, 1]) * 64 * 1.5
    assert 1e-3 < err < bound


def test_scale_jitter_keeps_projection_and_zeros():
    c = _crop()
    Kc = transforms.transformed_intrinsics(K, c["origin"], 64, "scale")
    for s in (0.9, 1.1):
        out = transforms.scale_jitter(c, s)
        assert _reprojection_error(out, Kc) < 1e-3
        np.testing.assert_allclose(np.asarray(out["xyz"]), np.asarray(c["xyz"]) * s, rtol=1e-6)


@pytest.mark.parametrize("fn", [transforms.hflip, transforms.vflip, lambda s: transforms.rot90(s, 1), lambda s: transforms.scale_jitter(s, 0.95)])
def test_invalid_pixels_stay_exact_positive_zero(fn):
    out = fn(_crop())
    xyz, valid = np.asarray(out["xyz"]), np.asarray(out["valid"])
    assert (~valid).any()
    bad = xyz[~valid]
    assert np.all(bad == 0) and not np.any(np.signbit(bad))
    assert np.all(xyz[valid][:, 2] > 0)


def test_labels_and_centre_move_with_pixels():
    c = _crop()
    lab, cen = np.asarray(c["label"]), np.asarray(c["centre"])
    r, col = int(cen[0]), int(cen[1])
    h, w = lab.shape
    marker = np.zeros_like(lab)
    marker[r, col] = 1
    c2 = dict(c, marker=jnp.asarray(marker))
    for fn, expect_lab in [(transforms.hflip, lab[:, ::-1]), (transforms.vflip, lab[::-1]),
                           (lambda s: transforms.rot90(s, 1), np.rot90(lab, 1)),
                           (lambda s: transforms.rot90(s, -1), np.rot90(lab, -1))]:
        out = fn(c2)
        np.testing.assert_array_equal(np.asarray(out["label"]), expect_lab)
        rr, cc = np.argwhere(np.asarray(out["marker"]))[0]
        np.testing.assert_allclose(np.asarray(out["centre"]), [rr, cc])
        np.testing.assert_array_equal(np.asarray(out["origin"]), np.asarray(c["origin"]))


@pytest.mark.slow
def test_jit_and_vmap_match_plain_calls():
    crops = [_crop(seed) for seed in range(3)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *crops)
    for fn in [transforms.hflip, transforms.vflip, lambda s: transforms.rot90(s, 1), lambda s: transforms.rot90(s, -1)]:
        _assert_tree_equal(jax.jit(fn)(crops[0]), fn(crops[0]))
        vb = jax.vmap(fn)(batch)
        for i, c in enumerate(crops):
            _assert_tree_equal(jax.tree_util.tree_map(lambda a: a[i], vb), fn(c))
    sj = lambda s, f: transforms.scale_jitter(s, f)
    f = jnp.array([0.9, 1.0, 1.1])
    vb = jax.vmap(sj)(batch, f)
    for i, c in enumerate(crops):
        np.testing.assert_allclose(np.asarray(vb["xyz"][i]), np.asarray(sj(c, f[i])["xyz"]), rtol=1e-6)
    # crop with traced centre, under vmap
    full = [_scene(seed) for seed in range(3)]
    fb = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *full)
    centres = jnp.array([[30.0, 40.0], [60.0, 100.0], [110.0, 190.0]])
    cb = jax.vmap(lambda s, c: transforms.crop(s, c, 48))(fb, centres)
    for i in range(3):
        _assert_tree_equal(jax.tree_util.tree_map(lambda a: a[i], cb), transforms.crop(full[i], centres[i], 48))


@pytest.mark.slow
def test_augment_segmenter_jit_vmap_and_consistency():
    cfg = dict(SEG_AUG, crop_size=40, rot_ks=(0, 1, 3))
    crops = [_crop(seed) for seed in range(4)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *crops)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    aug = lambda s, k: transforms.augment_segmenter(s, k, cfg, return_params=True)
    vb, vp = jax.jit(jax.vmap(aug))(batch, keys)
    assert vb["xyz"].shape == (4, 40, 40, 3)
    seen_k = set()
    for i, c in enumerate(crops):
        s_i, p_i = aug(c, keys[i])
        got = jax.tree_util.tree_map(lambda a: a[i], vb)
        for k in s_i:
            np.testing.assert_allclose(np.asarray(got[k]), np.asarray(s_i[k]), rtol=1e-6, err_msg=k)
        # rebuild the transform sequence and check re-projection
        names = (["hflip"] if bool(p_i["hflip"]) else []) + (["vflip"] if bool(p_i["vflip"]) else [])
        kk = int(p_i["k"])
        seen_k.add(kk)
        names += {0: [], 1: ["rot90"], 3: ["rot270"]}[kk]
        Kt = transforms.transformed_intrinsics(K, s_i["origin"], 40, names or "identity")
        assert _reprojection_error(s_i, Kt) < 1e-3
        assert 0.9 <= float(p_i["scale"]) <= 1.1
    # several keys exercise several branches
    aug_j = jax.jit(aug)
    ks = {int(aug_j(crops[0], jax.random.PRNGKey(i))[1]["k"]) for i in range(20)}
    assert ks == {0, 1, 3}


def test_rgb_flip_moves_target():
    rng = np.random.default_rng(1)
    rgb = jnp.asarray(rng.uniform(size=(30, 50, 3)).astype(np.float32))
    centre = jnp.array([7.0, 12.0])
    # a bright dot at the target pixel follows the target
    rgb = rgb.at[7, 12].set(5.0)
    for horizontal in (True, False):
        out, c = transforms.flip_rgb_target(rgb, centre, horizontal)
        r, col = np.unravel_index(np.argmax(np.asarray(out)[..., 0]), (30, 50))
        np.testing.assert_allclose(np.asarray(c), [r, col])
        back, c2 = transforms.flip_rgb_target(out, c, horizontal)
        np.testing.assert_array_equal(np.asarray(back), np.asarray(rgb))
        np.testing.assert_allclose(np.asarray(c2), np.asarray(centre))


@pytest.mark.slow
def test_augment_localiser_target_follows_flips():
    rgb = np.zeros((30, 50, 3), np.uint8)
    rgb[7, 12] = 255
    cfg = dict(LOC_AUG, brightness=0.0, contrast=0.0, saturation=0.0)  # geometry only
    outs = set()
    for i in range(16):
        out, c = transforms.augment_localiser(jnp.asarray(rgb), jnp.array([7.0, 12.0]), jax.random.PRNGKey(i), cfg)
        r, col = np.unravel_index(np.argmax(np.asarray(out)[..., 0]), (30, 50))
        np.testing.assert_allclose(np.asarray(c), [r, col])
        outs.add((r, col))
    assert outs == {(7, 12), (7, 37), (22, 12), (22, 37)}
    # jit + vmap equal the plain call, with photometric jitter on
    rgbs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 30, 50, 3), dtype=np.uint8))
    cs = jnp.array([[3.0, 4.0], [10.0, 20.0], [25.0, 45.0]])
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    vo, vc = jax.jit(jax.vmap(lambda r, c, k: transforms.augment_localiser(r, c, k, LOC_AUG)))(rgbs, cs, keys)
    for i in range(3):
        o, c = transforms.augment_localiser(rgbs[i], cs[i], keys[i], LOC_AUG)
        np.testing.assert_allclose(np.asarray(vo[i]), np.asarray(o), atol=1e-6)
        np.testing.assert_allclose(np.asarray(vc[i]), np.asarray(c))


def test_photometric_adjustments():
    rng = np.random.default_rng(2)
    rgb = jnp.asarray(rng.uniform(0.2, 0.8, size=(8, 9, 3)).astype(np.float32))
    np.testing.assert_allclose(np.asarray(transforms.adjust_brightness(rgb, 0.1)), np.asarray(rgb) + 0.1, atol=1e-6)
    np.testing.assert_allclose(np.asarray(transforms.adjust_contrast(rgb, 1.0)), np.asarray(rgb), atol=1e-6)
    np.testing.assert_allclose(np.asarray(transforms.adjust_saturation(rgb, 1.0)), np.asarray(rgb), atol=1e-6)
    grey = np.asarray(transforms.adjust_saturation(rgb, 0.0))
    np.testing.assert_allclose(grey[..., 0], grey[..., 1], atol=1e-6)
    np.testing.assert_allclose(grey[..., 0], np.asarray(rgb) @ np.array([0.299, 0.587, 0.114]), atol=1e-6)
    flat = np.asarray(transforms.adjust_contrast(rgb, 0.0))
    assert np.ptp(flat) < 1e-6
    out = np.asarray(transforms.photometric_jitter(jnp.asarray((np.asarray(rgb) * 255).astype(np.uint8)),
                                          jax.random.PRNGKey(0), **JITTER))
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    assert not np.allclose(out, np.asarray(rgb), atol=1e-2)
    planes = np.asarray(transforms.photometric_jitter(jnp.moveaxis(rgb, -1, 0), jax.random.PRNGKey(1), **JITTER, channel_axis=0))
    np.testing.assert_allclose(np.moveaxis(planes, 0, -1),
                               np.asarray(transforms.photometric_jitter(rgb, jax.random.PRNGKey(1), **JITTER)), atol=1e-6)


def test_bad_input_errors():
    with pytest.raises(transforms.TransformError, match="valid"):
        transforms.hflip({"xyz": jnp.zeros((4, 4, 3))})
    with pytest.raises(transforms.TransformError, match="xyz"):
        transforms.hflip({"xyz": jnp.zeros((4, 5, 3)), "valid": jnp.zeros((4, 4), bool)})
    with pytest.raises(transforms.TransformError, match="unknown transform"):
        transforms.transformed_intrinsics(K, (0, 0), 10, "shear")
    c = _crop(hw=(64, 40))
    with pytest.raises(transforms.TransformError, match="square"):
        transforms.augment_segmenter(c, jax.random.PRNGKey(0), dict(SEG_AUG, crop_size=None))
    with pytest.raises(transforms.TransformError, match=r"augment settings \['rot_ks'\]"):
        transforms.augment_segmenter(c, jax.random.PRNGKey(0), {k: v for k, v in SEG_AUG.items() if k != "rot_ks"})
    with pytest.raises(transforms.TransformError, match=r"augment settings \['shift_px', 'rot_deg'\]"):
        transforms.augment_localiser(c["xyz"], jnp.zeros(2), jax.random.PRNGKey(0),
                            {k: v for k, v in LOC_AUG.items() if k not in ("shift_px", "rot_deg")})


def _blob(H, W, centre, sigma=1.5):
    rr, cc = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    b = np.exp(-((rr - centre[0]) ** 2 + (cc - centre[1]) ** 2) / (2 * sigma**2))
    return np.repeat(b[..., None], 3, -1).astype(np.float32), rr, cc


def _centroid(img, rr, cc):
    o = np.asarray(img)[..., 0]
    return np.array([(o * rr).sum() / o.sum(), (o * cc).sum() / o.sum()])


@pytest.mark.parametrize("scale, angle, shift", [(1.0, 0.0, (0.0, 0.0)), (1.1, 0.2, (3.0, -4.0)),
                                                 (0.9, -0.3, (-2.5, 1.5)), (1.0, np.pi / 2, (0.0, 0.0))])
@pytest.mark.slow
def test_warp_moves_target_with_the_pixels(scale, angle, shift):
    tgt = np.array([17.3, 31.7])
    img, rr, cc = _blob(40, 60, tgt)
    out, c = transforms.warp_rgb_target(jnp.asarray(img), tgt, scale, angle, jnp.asarray(shift))
    # the blob's centroid lands on the moved target (bilinear resampling: sub-0.05 px)
    np.testing.assert_allclose(_centroid(out, rr, cc), np.asarray(c), atol=0.05)
    # analytic target: A (p - m) + m + t with A = s R(angle)
    m = np.array([19.5, 29.5])
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    np.testing.assert_allclose(np.asarray(c), scale * R @ (tgt - m) + m + np.asarray(shift), atol=1e-4)


@pytest.mark.slow
def test_warp_identity_and_inverse():
    rng = np.random.default_rng(3)
    img = jnp.asarray(rng.uniform(size=(24, 36, 3)).astype(np.float32))
    out, c = transforms.warp_rgb_target(img, jnp.array([5.0, 7.0]), 1.0, 0.0, jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(out), np.asarray(img), atol=1e-6)
    np.testing.assert_allclose(np.asarray(c), [5.0, 7.0], atol=1e-6)
    # a quarter turn of a square image is a pixel permutation: equals jnp.rot90 (counter-clockwise)
    sq = img[:, :24]
    out, _ = transforms.warp_rgb_target(sq, jnp.zeros(2), 1.0, np.pi / 2, jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(out), np.asarray(jnp.rot90(sq, 1)), atol=1e-5)
    # the inverse similarity brings the target back exactly
    s, a, t = 1.08, 0.15, jnp.array([2.0, -3.0])
    _, c1 = transforms.warp_rgb_target(img, jnp.array([9.0, 20.0]), s, a, t)
    A = np.asarray(transforms.similarity_matrix(s, a))
    t_inv = -np.linalg.inv(A) @ np.asarray(t)
    _, c2 = transforms.warp_rgb_target(img, c1, 1.0 / s, -a, t_inv)
    np.testing.assert_allclose(np.asarray(c2), [9.0, 20.0], atol=1e-4)


@pytest.mark.slow
def test_augment_localiser_geometry():
    tgt = np.array([14.2, 23.6])
    img, rr, cc = _blob(40, 60, tgt)
    cfg = dict(LOC_AUG, brightness=0.0, contrast=0.0, saturation=0.0, shift_px=5.0, scale_min=0.9, scale_max=1.1,
               rot_deg=15.0)
    fn = jax.jit(jax.vmap(lambda r, c, k: transforms.augment_localiser(r, c, k, cfg)))
    keys = jax.random.split(jax.random.PRNGKey(2), 8)
    outs, cs = fn(jnp.repeat(jnp.asarray(img)[None], 8, 0), jnp.repeat(jnp.asarray(tgt)[None], 8, 0), keys)
    moved = []
    for i in range(8):
        np.testing.assert_allclose(_centroid(outs[i], rr, cc), np.asarray(cs[i]), atol=0.05)
        o, c = transforms.augment_localiser(jnp.asarray(img), tgt, keys[i], cfg)  # jit + vmap = plain call
        np.testing.assert_allclose(np.asarray(outs[i]), np.asarray(o), atol=1e-5)
        moved.append(np.asarray(c))
    assert len({tuple(np.round(c, 3)) for c in moved}) == 8  # every draw differs
    rgb = jnp.asarray(np.random.default_rng(0).integers(0, 256, (30, 50, 3), dtype=np.uint8))
    for bad in (dict(scale_min=1.2, scale_max=1.1), dict(shift_px=-1.0), dict(scale_min=0.0)):
        with pytest.raises(transforms.TransformError):
            transforms.augment_localiser(rgb, jnp.array([3.0, 4.0]), jax.random.PRNGKey(0), dict(LOC_AUG, **bad))
