"""Losses against NumPy references and known values."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from mreg.train import losses


def _data(seed=0, shape=(3, 6, 7)):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 3, size=shape).astype(np.float32)
    label = (rng.uniform(size=shape) < 0.4).astype(np.float32)
    mask = rng.uniform(size=shape) > 0.25
    return logits, label, mask


def test_localiser_loss_known_value():
    pred = jnp.array([[10.0, 20.0], [0.0, 0.0]])
    tgt = jnp.array([[13.0, 24.0], [1.0, 0.0]])
    np.testing.assert_allclose(losses.localiser_loss(pred, tgt), (25.0 + 1.0) / 2)
    g = jax.grad(lambda p: losses.localiser_loss(p, tgt))(pred)
    np.testing.assert_allclose(np.asarray(g), np.asarray(pred - tgt))  # d/dp mean |p-t|^2 = 2(p-t)/B
    with pytest.raises(losses.LossError):
        losses.localiser_loss(pred, tgt[:, :1])


def test_localiser_distance_loss_known_value_and_smooth_at_zero():
    pred = jnp.array([[10.0, 20.0], [0.0, 0.0]])
    tgt = jnp.array([[13.0, 24.0], [0.0, 0.0]])
    np.testing.assert_allclose(losses.localiser_distance_loss(pred, tgt, eps=1.0), (np.sqrt(26.0) - 1) / 2, rtol=1e-6)
    g = np.asarray(jax.grad(lambda p: losses.localiser_distance_loss(p, tgt))(pred))
    assert np.all(np.isfinite(g)) and np.allclose(g[1], 0.0)
    np.testing.assert_allclose(g[0], (np.array([-3.0, -4.0]) / np.sqrt(26.0)) / 2, rtol=1e-6)


def test_heatmap_js_against_numpy():
    rng = np.random.default_rng(3)
    pos = np.stack(np.meshgrid(np.arange(4) * 16.0 + 7, np.arange(6) * 16.0 + 7, indexing="ij"), -1)
    tgt = np.array([[30.0, 50.0], [5.0, 90.0]])
    heat = rng.random((2, 4, 6))
    heat /= heat.sum((1, 2), keepdims=True)
    q = np.exp(-0.5 * ((pos[None] - tgt[:, None, None]) ** 2).sum(-1) / 12.0 ** 2)
    q /= q.sum((1, 2), keepdims=True)
    np.testing.assert_allclose(losses.gaussian_heatmap(jnp.asarray(pos), jnp.asarray(tgt), 12.0), q, rtol=1e-5, atol=1e-7)
    m = (heat + q) / 2
    js = 0.5 * (heat * np.log(heat / m)).sum((1, 2)) + 0.5 * (q * np.log(np.maximum(q, 1e-300) / m)).sum((1, 2))
    got = losses.heatmap_js_loss(jnp.asarray(heat, jnp.float32), jnp.asarray(pos), jnp.asarray(tgt), 12.0)
    np.testing.assert_allclose(got, js.mean(), rtol=1e-4)
    q32 = losses.gaussian_heatmap(jnp.asarray(pos), jnp.asarray(tgt), 12.0)
    assert float(losses.heatmap_js_loss(q32, jnp.asarray(pos), jnp.asarray(tgt), 12.0)) == pytest.approx(0.0, abs=1e-6)
    onehot = np.zeros((2, 4, 6)); onehot[0, 0, 0] = onehot[1, 3, 5] = 1.0  # far from both targets' blobs
    far = losses.heatmap_js_loss(jnp.asarray(onehot, jnp.float32), jnp.asarray(pos), jnp.asarray(tgt), 2.0)
    assert float(far) == pytest.approx(np.log(2), rel=1e-3)  # disjoint supports: JS = log 2


def test_mse_matches_eq2_and_mask():
    logits, label, mask = _data()
    p = 1 / (1 + np.exp(-logits))
    np.testing.assert_allclose(losses.mse_pixel_loss(jnp.asarray(p), jnp.asarray(label)), np.mean((p - label) ** 2),
                               rtol=1e-5)
    np.testing.assert_allclose(losses.mse_pixel_loss(jnp.asarray(p), jnp.asarray(label), jnp.asarray(mask)),
                               np.mean(((p - label) ** 2)[mask]), rtol=1e-5)
    # via the dispatcher with the sigmoid and relu heads
    np.testing.assert_allclose(losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(label), jnp.asarray(mask)),
                               np.mean(((p - label) ** 2)[mask]), rtol=1e-5)
    r = np.maximum(logits, 0)
    np.testing.assert_allclose(losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(label), jnp.asarray(mask),
                                                   activation="relu"),
                               np.mean(((r - label) ** 2)[mask]), rtol=1e-5)
    # masked-out pixels do not matter
    garbage = np.where(mask, logits, 1e4).astype(np.float32)
    np.testing.assert_allclose(losses.segmentation_loss(jnp.asarray(garbage), jnp.asarray(label), jnp.asarray(mask)),
                               np.mean(((p - label) ** 2)[mask]), rtol=1e-5)
    assert float(losses.mse_pixel_loss(jnp.ones((1, 2, 2)), jnp.ones((1, 2, 2)), jnp.zeros((1, 2, 2)))) == 0.0


def test_bce_matches_numpy_and_is_stable():
    logits, label, mask = _data(1)
    p = 1 / (1 + np.exp(-logits.astype(np.float64)))
    ref = -(label * np.log(p) + (1 - label) * np.log(1 - p))
    np.testing.assert_allclose(losses.bce_with_logits(jnp.asarray(logits), jnp.asarray(label), jnp.asarray(mask)),
                               ref[mask].mean(), rtol=1e-5)
    ref_w = -(2.5 * label * np.log(p) + (1 - label) * np.log(1 - p))
    np.testing.assert_allclose(losses.bce_with_logits(jnp.asarray(logits), jnp.asarray(label), pos_weight=2.5),
                               ref_w.mean(), rtol=1e-5)
    # known values: logit 0 -> log 2; huge logits stay finite and exact
    np.testing.assert_allclose(losses.bce_with_logits(jnp.zeros((1, 1, 1)), jnp.ones((1, 1, 1))), np.log(2), rtol=1e-6)
    big = losses.bce_with_logits(jnp.array([[[200.0, -200.0]]]), jnp.array([[[0.0, 1.0]]]))
    np.testing.assert_allclose(big, 200.0, rtol=1e-6)


def test_soft_dice_numpy_and_known_values():
    logits, label, mask = _data(2)
    p = 1 / (1 + np.exp(-logits))
    ref = []
    for b in range(p.shape[0]):
        m = mask[b]
        inter = (p[b] * label[b])[m].sum()
        ref.append(1 - (2 * inter + 1) / (p[b][m].sum() + label[b][m].sum() + 1))
    np.testing.assert_allclose(losses.soft_dice_loss(jnp.asarray(p), jnp.asarray(label), jnp.asarray(mask)),
                               np.mean(ref), rtol=1e-5)
    lab = jnp.array([[[1.0, 0.0], [1.0, 0.0]]])
    np.testing.assert_allclose(losses.soft_dice_loss(lab, lab, eps=0.0), 0.0, atol=1e-7)  # perfect
    np.testing.assert_allclose(losses.soft_dice_loss(1 - lab, lab, eps=0.0), 1.0)  # disjoint
    np.testing.assert_allclose(losses.soft_dice_loss(jnp.zeros((1, 2, 2)), jnp.zeros((1, 2, 2))), 0.0)  # empty: eps
    bd = losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(label), jnp.asarray(mask), kind="bce_dice",
                             dice_weight=0.5)
    np.testing.assert_allclose(bd, float(losses.bce_with_logits(jnp.asarray(logits), jnp.asarray(label), jnp.asarray(mask)))
                               + 0.5 * np.mean(ref), rtol=1e-5)


def test_gradients_finite_and_errors():
    logits, label, mask = _data(3)
    for kind in losses.SEGMENTATION_LOSSES:
        g = jax.jit(jax.grad(lambda x: losses.segmentation_loss(x, jnp.asarray(label), jnp.asarray(mask), kind=kind)))(
            jnp.asarray(logits))
        assert np.all(np.isfinite(np.asarray(g)))
        assert np.all(np.asarray(g)[~mask] == 0), kind
    with pytest.raises(losses.LossError, match="unknown"):
        losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(label), kind="focal")
    with pytest.raises(losses.LossError, match="does not match"):
        losses.bce_with_logits(jnp.zeros((1, 2, 2)), jnp.zeros((1, 2, 3)))
