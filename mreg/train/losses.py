"""Training losses (paper section II-B/C) and better-suited alternatives, all pixel-masked.

Segmenter inputs: ``logits`` (B, H, W) from ``mreg.models.UNet``, ``label`` (B, H, W) femur
target in [0, 1] (convert class ids with ``mreg.data.transforms.femur_target``), ``mask``
(B, H, W) of pixels that count (valid, not padded; None = all). Pixel losses average over all
counted pixels of the batch (for equal-size unmasked images this is the mean over images of eq. 2);
a batch with no counted pixel gives 0. Dice is per image, averaged over images.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mreg.models.unet import head

SEGMENTATION_LOSSES = ("mse", "bce", "dice", "bce_dice")
LOCALISER_LOSSES = ("sq_distance", "distance", "distance_js")


class LossError(ValueError):
    """Inputs or a loss name a loss cannot use."""


def _mask(mask, like):
    if mask is None:
        return jnp.ones(like.shape, jnp.float32)
    if mask.shape != like.shape:
        raise LossError(f"mask shape {mask.shape} does not match {like.shape}")
    return (jnp.asarray(mask) > 0).astype(jnp.float32)


def _check(pred, label):
    if pred.shape != label.shape:
        raise LossError(f"prediction shape {pred.shape} does not match label shape {label.shape}")
    return jnp.asarray(label, jnp.float32)


def _masked_mean(x, m):
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def localiser_loss(pred_rc, target_rc):
    """Squared distance in px^2 between predicted and target (row, col), (B, 2): mean over batch."""
    if pred_rc.shape != target_rc.shape or pred_rc.shape[-1] != 2:
        raise LossError(f"pred {pred_rc.shape} and target {target_rc.shape} must both be (B, 2)")
    return jnp.mean(jnp.sum((pred_rc - target_rc) ** 2, -1))


def localiser_distance_loss(pred_rc, target_rc, eps=1.0):
    """Euclidean distance in px between predicted and target (row, col), (B, 2): mean over batch.

    ``sqrt(d^2 + eps^2) - eps`` (smooth at 0, ``eps`` px): the loss is the error the localiser is
    scored by, so large misses weigh no more than their pixels (the squared distance weighs them by d)."""
    if pred_rc.shape != target_rc.shape or pred_rc.shape[-1] != 2:
        raise LossError(f"pred {pred_rc.shape} and target {target_rc.shape} must both be (B, 2)")
    d2 = jnp.sum((pred_rc - target_rc) ** 2, -1)
    return jnp.mean(jnp.sqrt(d2 + eps ** 2) - eps)


def gaussian_heatmap(positions, target_rc, sigma_px):
    """(B, h, w) normalised isotropic Gaussian at ``target_rc`` (B, 2) sampled at the cell centres
    ``positions`` (h, w, 2) (row, col), width ``sigma_px`` (same pixels as the positions)."""
    d2 = jnp.sum((positions[None] - target_rc[:, None, None, :]) ** 2, -1)
    logits = -0.5 * d2 / jnp.square(sigma_px)
    B, h, w = d2.shape
    return jax.nn.softmax(logits.reshape(B, h * w), -1).reshape(B, h, w)


def heatmap_js_loss(heat, positions, target_rc, sigma_px):
    """Jensen-Shannon divergence (nats, mean over batch) between the localiser's heatmap (B, h, w)
    (a distribution over cells) and ``gaussian_heatmap`` at the target: the DSNT regulariser
    (Nibali et al. 2018), which keeps the heatmap a compact blob on the target instead of any
    distribution whose mean happens to land there."""
    q = gaussian_heatmap(positions, target_rc, sigma_px)
    p = jnp.asarray(heat, jnp.float32)
    m = 0.5 * (p + q)
    kl = lambda a, b: jnp.sum(a * (jnp.log(jnp.maximum(a, 1e-12)) - jnp.log(jnp.maximum(b, 1e-12))), (1, 2))
    return jnp.mean(0.5 * kl(p, m) + 0.5 * kl(q, m))


def mse_pixel_loss(pred, label, mask=None):
    """Mean squared pixel error (eq. 2) of activated outputs ``pred`` (sigmoid or ReLU)."""
    label = _check(pred, label)
    return _masked_mean((pred - label) ** 2, _mask(mask, pred))


def bce_with_logits(logits, label, mask=None, pos_weight=1.0):
    """Binary cross-entropy on logits (numerically stable), positives weighted by ``pos_weight``."""
    label = _check(logits, label)
    # -[w y log s(x) + (1-y) log(1-s(x))], log s(x) = -softplus(-x), log(1-s(x)) = -softplus(x)
    per = pos_weight * label * jax.nn.softplus(-logits) + (1.0 - label) * jax.nn.softplus(logits)
    return _masked_mean(per, _mask(mask, logits))


def soft_dice_loss(prob, label, mask=None, eps=1.0):
    """1 - (2 sum p l + eps) / (sum p + sum l + eps) per image over counted pixels; mean over images."""
    label = _check(prob, label)
    m = _mask(mask, prob)
    axes = tuple(range(1, prob.ndim))
    inter = jnp.sum(prob * label * m, axes)
    denom = jnp.sum(prob * m, axes) + jnp.sum(label * m, axes)
    return jnp.mean(1.0 - (2.0 * inter + eps) / (denom + eps))


def segmentation_loss(logits, label, mask=None, kind="mse", activation="sigmoid", dice_weight=1.0,
                      pos_weight=1.0):
    """Segmenter loss by name from logits.

    'mse' (the paper: eq. 2 on ``activation(logits)``, 'relu' for the pre-training phase then
    'sigmoid'), 'bce', 'dice' (soft Dice on sigmoid), 'bce_dice' (bce + dice_weight * dice).
    """
    if kind == "mse":
        return mse_pixel_loss(head(logits, activation), label, mask)
    if kind == "bce":
        return bce_with_logits(logits, label, mask, pos_weight)
    if kind == "dice":
        return soft_dice_loss(jax.nn.sigmoid(logits), label, mask)
    if kind == "bce_dice":
        return (bce_with_logits(logits, label, mask, pos_weight)
                + dice_weight * soft_dice_loss(jax.nn.sigmoid(logits), label, mask))
    raise LossError(f"unknown segmentation loss {kind!r}; known: {SEGMENTATION_LOSSES}")
