"""Localiser and U-Net: shapes, parameter counts (analytic), position map, batch stats, signatures."""

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax
import pytest

from mreg import models
from mreg.models.localiser import KERNELS, STRIDES, layer_geometry, position_map
from mreg.data import transforms


def _init(model, shape, seed=0):
    return models.init_variables(model, seed, shape)  # an 'rbg' key: fast to compile on CPU


# ----------------------------------------------------------------------------- localiser

def _support_centres(n, pool_after):
    """Receptive-field centres by lax: push a one-hot back through ones-kernel 'SAME' windows."""
    def chain(x):
        for k, s in layer_geometry(pool_after):
            x = lax.reduce_window(x, 0.0, lax.add, (k,), (s,), "SAME")
        return x
    x0 = jnp.zeros(n)
    out, vjp = jax.vjp(chain, x0)
    centres, interior = [], []
    for o in range(out.shape[0]):
        (g,) = vjp(jnp.zeros(out.shape[0]).at[o].set(1.0))
        idx = np.nonzero(np.asarray(g))[0]
        centres.append((idx.min() + idx.max()) / 2)
        interior.append(idx.min() > 0 and idx.max() < n - 1)
    return np.array(centres), np.array(interior)


@pytest.mark.parametrize("pool_after", [(0, 1), (0, 1, 4)])
def test_position_map_is_receptive_field_centre(pool_after):
    pos = position_map(355, 627, pool_after)
    for axis, n in ((0, 355), (1, 627)):
        c, interior = _support_centres(n, pool_after)
        line = pos[:, 0, 0] if axis == 0 else pos[0, :, 1]
        assert line.shape == c.shape
        assert interior.sum() >= 3
        np.testing.assert_allclose(line[interior], c[interior])
    if pool_after == (0, 1):  # the default map spans the image, centred
        assert 0 <= pos[..., 0].min() and pos[..., 0].max() <= 354
        np.testing.assert_allclose(pos.reshape(-1, 2).mean(0), [177, 313], atol=2)


def _localiser_param_count(widths):
    n, cin = 0, 3
    for c, k in zip(widths, KERNELS):
        n += k * k * cin * c + 2 * c  # conv (no bias) + BN scale/bias
        cin = c
    return n + cin + 1  # 1x1 score conv with bias


@pytest.mark.slow
def test_localiser_shapes_heatmap_and_batch_stats():
    model = models.Localiser(widths=(8, 16, 16, 16, 8), dropout=0.3, pool_after=(0, 1))
    shape = (2, 99, 163, 3)
    v = _init(model, shape)
    assert models.param_count(v["params"]) == _localiser_param_count((8, 16, 16, 16, 8))
    x = jnp.asarray(np.random.default_rng(1).normal(size=shape), jnp.float32)
    centre, heat = jax.jit(model.apply)(v, x)
    h, w = position_map(99, 163, (0, 1)).shape[:2]
    assert centre.shape == (2, 2) and heat.shape == (2, h, w)
    np.testing.assert_allclose(np.asarray(heat.sum((1, 2))), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(centre),
                               np.einsum("bhw,hwc->bc", np.asarray(heat), position_map(99, 163, (0, 1))), rtol=1e-5)
    assert np.all(np.asarray(centre) >= 0) and np.all(np.asarray(centre) <= [98, 162])
    # train mode: batch stats move, dropout depends on the rng
    f = jax.jit(lambda v, x, r: model.apply(v, x, train=True, rngs={"dropout": r}, mutable=["batch_stats"]))
    (c1, _), upd = f(v, x, jax.random.key(0, impl="rbg"))
    (c2, _), _ = f(v, x, jax.random.key(1, impl="rbg"))
    old, new = jax.tree_util.tree_leaves(v["batch_stats"]), jax.tree_util.tree_leaves(upd["batch_stats"])
    assert any(not np.allclose(a, b) for a, b in zip(old, new))
    assert not np.allclose(np.asarray(c1), np.asarray(c2))


@pytest.mark.slow
@pytest.mark.parametrize("widths", [models.CPU_WIDTHS, models.PAPER_WIDTHS])
def test_localiser_builds_at_input_size(widths):
    model = models.Localiser(widths=widths, dropout=0.0, pool_after=(0, 1))
    v = _init(model, (1,) + models.LOCALISER_INPUT_HW + (3,))
    assert models.param_count(v["params"]) == _localiser_param_count(widths)
    centre, heat = jax.jit(model.apply)(v, jnp.zeros((1,) + models.LOCALISER_INPUT_HW + (3,)))
    assert centre.shape == (1, 2) and heat.shape == (1, 23, 40)


def test_normalise_rgb():
    u8 = jnp.array([[[0, 128, 255]]], jnp.uint8)
    np.testing.assert_allclose(np.asarray(models.normalise_rgb(u8)), [[[-2.0, (128 / 255 - 0.5) / 0.25, 2.0]]], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(models.normalise_rgb(u8.astype(jnp.float32) / 255)),
                               np.asarray(models.normalise_rgb(u8)), rtol=1e-6)


# ----------------------------------------------------------------------------- U-Net

def _unet_param_count(base, depth, cin=4, bn=True):
    def block(ci, w):
        extra = 2 * w if bn else w  # BN scale+bias, or conv bias
        return 9 * ci * w + extra + 9 * w * w + extra
    n, c = 0, cin
    for i in range(depth):
        n += block(c, base * 2 ** i)
        c = base * 2 ** i
    n += block(c, base * 2 ** depth)
    c = base * 2 ** depth
    for i in reversed(range(depth)):
        w = base * 2 ** i
        n += 4 * c * w + w  # transposed conv with bias
        n += block(2 * w, w)
        c = w
    return n + c + 1


@pytest.mark.slow
def test_unet_default_shapes_heads_and_batch_stats():
    model = models.UNet(**models.CPU_UNET, in_channels=4, use_batchnorm=True, dropout=0.2)
    v = _init(model, (1, 32, 32, 4))  # parameters do not depend on the crop size
    assert models.param_count(v["params"]) == _unet_param_count(16, 3)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 128, 128, 4)), jnp.float32)
    apply = jax.jit(model.apply, static_argnames=("train", "activate"))
    logits = apply(v, x)
    assert logits.shape == (2, 128, 128)
    p = apply(v, x, activate=True)
    np.testing.assert_allclose(np.asarray(p), 1 / (1 + np.exp(-np.asarray(logits))), rtol=1e-5, atol=1e-6)
    relu = models.UNet(**models.CPU_UNET, in_channels=4, use_batchnorm=True, dropout=0.2, head_activation="relu")
    np.testing.assert_allclose(np.asarray(relu.apply(v, x, activate=True)), np.maximum(np.asarray(logits), 0),
                               atol=1e-6)
    out, upd = model.apply(v, x, train=True, rngs={"dropout": jax.random.key(0, impl="rbg")}, mutable=["batch_stats"])
    assert out.shape == (2, 128, 128)
    old, new = jax.tree_util.tree_leaves(v["batch_stats"]), jax.tree_util.tree_leaves(upd["batch_stats"])
    assert all(not np.allclose(a, b) for a, b in zip(old, new))
    with pytest.raises(ValueError, match="divisible"):
        model.apply(v, jnp.zeros((1, 36, 36, 4)))
    with pytest.raises(ValueError, match="4"):
        model.apply(v, jnp.zeros((1, 32, 32, 3)))


@pytest.mark.slow
def test_unet_variants_param_counts():
    for kw in (dict(base_width=8, depth=2, in_channels=3, use_batchnorm=True),
               dict(base_width=4, depth=3, in_channels=4, use_batchnorm=False)):
        model = models.UNet(**kw, dropout=0.0)
        v = _init(model, (1, 16, 16, kw["in_channels"]))
        assert models.param_count(v["params"]) == _unet_param_count(kw["base_width"], kw["depth"], kw["in_channels"],
                                                                kw["use_batchnorm"])


@pytest.mark.slow
def test_unet_paper_size_builds_at_128():
    model = models.UNet(**models.PAPER_UNET, in_channels=4, use_batchnorm=True, dropout=0.0)
    v = _init(model, (1, 128, 128, 4))
    n = models.param_count(v["params"])
    assert n == _unet_param_count(64, 4)
    assert 30e6 < n < 32e6  # the classic U-Net's ~31 M
    out = jax.jit(model.apply)(v, jnp.zeros((1, 128, 128, 4)))
    assert out.shape == (1, 128, 128)


@pytest.mark.slow
def test_normalise_point_map():
    rng = np.random.default_rng(0)
    xyz = rng.normal([10, -20, 500], [30, 30, 20], size=(2, 16, 16, 3)).astype(np.float32)
    valid = rng.uniform(size=(2, 16, 16)) > 0.3
    xyz[~valid] = 0
    out = np.asarray(models.normalise_point_map(jnp.asarray(xyz), jnp.asarray(valid)))
    for b in range(2):
        med = np.median(xyz[b][valid[b]], axis=0)
        np.testing.assert_allclose(out[b][valid[b]], (xyz[b][valid[b]] - med) / models.POINT_SCALE_MM, rtol=1e-5, atol=1e-6)
        assert np.all(out[b][~valid[b]] == 0)
    # all invalid -> zeros, no NaN
    z = np.asarray(models.normalise_point_map(jnp.ones((8, 8, 3)), jnp.zeros((8, 8), bool)))
    assert np.all(z == 0)
    # commutes with the flips/rotations of the augmentation (values transform the same way)
    s = {"xyz": jnp.asarray(xyz[0]), "valid": jnp.asarray(valid[0])}
    for fn in (transforms.hflip, transforms.vflip, lambda q: transforms.rot90(q, 1)):
        a = models.normalise_point_map(fn(s)["xyz"], fn(s)["valid"])
        b = fn({"xyz": models.normalise_point_map(s["xyz"], s["valid"]), "valid": s["valid"]})["xyz"]
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    x4 = models.unet_input(jnp.asarray(xyz), jnp.asarray(valid))
    assert x4.shape == (2, 16, 16, 4)
    np.testing.assert_array_equal(np.asarray(x4[..., 3]), valid.astype(np.float32))


# ----------------------------------------------------------------------------- signatures

UNET_CFG = {"architecture": "unet", "base_width": 8, "depth": 2, "in_channels": 4, "use_batchnorm": True,
            "dropout": 0.1}


def test_signatures_and_build():
    u = models.build_model(UNET_CFG)
    assert isinstance(u, models.UNet) and u.base_width == 8 and u.depth == 2 and u.dropout == 0.1
    sig = models.model_signature(u)
    assert sig == {"architecture": "unet", "base_width": 8, "depth": 2, "in_channels": 4, "use_batchnorm": True}
    assert models.model_signature(UNET_CFG) == sig
    models.check_signature(sig, dict(sig))
    with pytest.raises(models.ModelMismatchError, match="base_width: expected 8, checkpoint has 16"):
        models.check_signature(sig, models.model_signature(dict(UNET_CFG, **models.CPU_UNET)))
    loc = models.model_signature(models.build_model({"architecture": "localiser", "widths": [8, 8, 8, 8, 8], "dropout": 0.0,
                                             "pool_after": [0, 1]}))
    assert loc == {"architecture": "localiser", "widths": [8, 8, 8, 8, 8], "pool_after": [0, 1]}
    with pytest.raises(models.ModelMismatchError, match="architecture"):
        models.check_signature(sig, loc)
    with pytest.raises(models.ModelMismatchError, match="unknown architecture"):
        models.build_model({"architecture": "resnet"})


def test_build_model_needs_every_field_of_the_config_and_no_other():
    """The model block of a config is the one home of the network's size: no module default fills a gap."""
    no_channels = {k: v for k, v in UNET_CFG.items() if k != "in_channels"}
    with pytest.raises(models.ModelMismatchError, match=r"missing fields \['in_channels'\]"):
        models.build_model(no_channels)
    with pytest.raises(models.ModelMismatchError, match=r"unknown fields \['widths'\]"):
        models.build_model(dict(UNET_CFG, widths=(8, 8, 8, 8, 8)))
    with pytest.raises(models.ModelMismatchError, match=r"missing fields \['dropout', 'pool_after'\]"):
        models.build_model({"architecture": "localiser", "widths": [8, 8, 8, 8, 8]})
    # module constants outside the configs keep their values: the sigmoid head, BN momentum 0.9
    assert models.build_model(UNET_CFG).head_activation == "sigmoid"


def test_flip_average_maps_mirrored_predictions_back_and_cancels_a_flipping_bias():
    from mreg.models.localiser import flip_average

    rng = np.random.default_rng(0)
    img = np.zeros((3, 9, 14, 3), np.float32)
    rc = np.stack([rng.integers(0, 9, 3), rng.integers(0, 14, 3)], 1)
    img[np.arange(3), rc[:, 0], rc[:, 1]] = 1.0

    def brightest(x):  # an exactly flip-equivariant "localiser": the bright pixel's (row, col)
        flat = jnp.argmax(x[..., 0].reshape(x.shape[0], -1), axis=1)
        return jnp.stack([flat // x.shape[2], flat % x.shape[2]], 1).astype(jnp.float32)

    for tta in ("none", "h", "hv"):
        np.testing.assert_allclose(flip_average(brightest, img, tta), rc, atol=1e-6)
    biased = lambda x: brightest(x) + jnp.array([2.0, 3.0])  # a bias fixed in image axes flips with the image
    np.testing.assert_allclose(flip_average(biased, img, "none"), rc + [2.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(flip_average(biased, img, "h"), rc + [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(flip_average(biased, img, "hv"), rc, atol=1e-6)
    with pytest.raises(ValueError, match="tta"):
        flip_average(brightest, img, "rot90")
