"""U-Net segmenter for point-map crops (paper section II-C, Fig. 3), flax.linen.

Input (``unet_input``): the normalised point map of a square crop (``normalise_point_map``), 3
channels; plus the validity mask as a 4th channel when ``in_channels == 4`` (invalid pixels hold 0
in the xyz channels, which is also a legal centred coordinate, so the mask disambiguates them); plus
the registered colour crop (3 channels, ``normalise_rgb``) when ``in_channels == 7``. The paper's
network sees the point map alone (3 or 4 channels); the colour channels go past it (the colour
image is registered to the point map pixel for pixel: the point map lives in the colour camera's
frame).

Architecture: ``depth`` down-steps; level i has ``base_width * 2**i`` channels, two 3x3 convs
(each + batch norm, optional, + ReLU) per level, 2x2 max-pool down, 2x2 stride-2 transposed
conv up, skip concatenation, and a 1x1 conv head giving one logit per pixel. ``PAPER_UNET``
(``base_width=64, depth=4``) is the classic U-Net (64-128-256-512-1024), the paper size;
``CPU_UNET`` (``base_width=16, depth=3``: 16-32-64-128) a CPU-sized one that
experiments/bench_models.py times. The size a training run uses is its config's ``model`` block
(experiments/configs/train_segmenter.py): the module's shape fields have no defaults. The crop
side must be divisible by ``2**depth``.

``head_activation`` is 'sigmoid' (the paper's output, a femur probability) or 'relu' (the paper's
pre-training head); the module returns logits, ``activate=True`` applies the head activation.
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp
import flax.linen as nn

from mreg.models.localiser import TTA_FLIPS, normalise_rgb

POINT_SCALE_MM = 50.0
PAPER_UNET = dict(base_width=64, depth=4)
CPU_UNET = dict(base_width=16, depth=3)


def normalise_point_map(xyz, valid, scale_mm=POINT_SCALE_MM, median_mm=None):
    """Centre a point-map crop and scale it: (..., H, W, 3) mm -> (..., H, W, 3) float32.

    Each coordinate has its median over the crop's valid pixels subtracted, and is divided by
    ``scale_mm`` (50 mm: a femur condyle region spans about +-1). Invalid pixels become 0; a crop
    with no valid pixel gives all zeros. Per-coordinate medians commute with the flips, rotations
    and scale jitter of ``mreg.data.transforms``, so augmenting before or after normalising is
    the same. Used by training and inference alike. ``median_mm`` (..., 3): those medians computed
    by the caller (``point_map_median``, on the host where a sort is cheaper than in XLA).
    """
    xyz = jnp.asarray(xyz, jnp.float32)
    valid = jnp.asarray(valid, bool)
    v = valid[..., None]
    if median_mm is None:
        med = jnp.nanmedian(jnp.where(v, xyz, jnp.nan), axis=(-3, -2), keepdims=True)
    else:
        med = jnp.asarray(median_mm, jnp.float32)[..., None, None, :]
    med = jnp.where(jnp.isfinite(med), med, 0.0)
    return jnp.where(v, (xyz - med) / scale_mm, 0.0)


def point_map_median(xyz, valid):
    """Per-coordinate median (3,) float32 of one crop's valid points, in NumPy (NaN without any)."""
    pts = np.asarray(xyz, np.float32)[np.asarray(valid, bool)]
    return np.median(pts, axis=0) if len(pts) else np.full(3, np.nan, np.float32)


UNET_CHANNELS = (3, 4, 7)  # xyz | xyz + validity | xyz + validity + rgb


def unet_input(xyz, valid, in_channels=4, rgb=None, scale_mm=POINT_SCALE_MM, median_mm=None):
    """Network input (..., H, W, in_channels) from a crop: normalised xyz (mm in), then the validity
    mask (4 and 7 channels), then the colour crop ``rgb`` (..., H, W, 3), uint8 or float in [0, 1],
    normalised as the localiser's input (7 channels only; required there). ``median_mm``: see
    ``normalise_point_map``."""
    if in_channels not in UNET_CHANNELS:
        raise ValueError(f"in_channels must be one of {UNET_CHANNELS}, got {in_channels}")
    x = normalise_point_map(xyz, valid, scale_mm, median_mm)
    if in_channels == 3:
        return x
    x = jnp.concatenate([x, jnp.asarray(valid, jnp.float32)[..., None]], -1)
    if in_channels == 4:
        return x
    if rgb is None:
        raise ValueError("a 7-channel U-Net needs the colour crop (rgb) beside the point map")
    rgb = normalise_rgb(rgb)
    if rgb.shape != x.shape[:-1] + (3,):
        raise ValueError(f"rgb crop {rgb.shape} does not match the point map {x.shape[:-1] + (3,)}")
    return jnp.concatenate([x, rgb], -1)


def flip_average_prob(predict_prob, x, tta="hv"):
    """Femur probability (B, H, W) averaged over a U-Net input and its mirror images.

    ``predict_prob`` maps (B, H, W, C) network inputs (``unet_input``) to (B, H, W) probabilities;
    ``tta`` a key of ``mreg.models.localiser.TTA_FLIPS`` ("none", "h": 2 passes, "hv": 4). A
    mirror image of the input is the input of the mirrored crop: its pixels flip and its centred x
    (horizontal) or y (vertical) channel changes sign (the validity and colour channels keep their
    values; per-coordinate medians commute with the sign change). Each pass's probability map is
    flipped back before the mean. The U-Net is trained with both flips.
    """
    if tta not in TTA_FLIPS:
        raise ValueError(f"tta must be one of {sorted(TTA_FLIPS)}, got {tta!r}")
    x = jnp.asarray(x)
    probs = [jnp.asarray(predict_prob(x))]
    for f in TTA_FLIPS[tta]:
        sign = jnp.ones(x.shape[-1], x.dtype)
        xf = x
        if "h" in f:
            xf, sign = xf[:, :, ::-1], sign.at[0].set(-1)
        if "v" in f:
            xf, sign = xf[:, ::-1], sign.at[1].set(-1)
        p = jnp.asarray(predict_prob(xf * sign))
        p = p[:, ::-1] if "v" in f else p
        probs.append(p[:, :, ::-1] if "h" in f else p)
    return jnp.mean(jnp.stack(probs), 0)


def head(logits, activation):
    """Apply the head activation ('sigmoid' or 'relu') to logits."""
    if activation == "sigmoid":
        return nn.sigmoid(logits)
    if activation == "relu":
        return nn.relu(logits)
    raise ValueError(f"head_activation must be 'sigmoid' or 'relu', got {activation!r}")


class _ConvBlock(nn.Module):
    width: int
    use_batchnorm: bool = True
    bn_momentum: float = 0.9

    @nn.compact
    def __call__(self, x, train):
        for j in range(2):
            x = nn.Conv(self.width, (3, 3), padding="SAME", use_bias=not self.use_batchnorm,
                        name=f"conv{j}")(x)
            if self.use_batchnorm:
                x = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum,
                                 name=f"bn{j}")(x)
            x = nn.relu(x)
        return x


class UNet(nn.Module):
    """U-Net: (B, H, W, in_channels) -> (B, H, W) logits (or activations with ``activate``).

    ``in_channels`` one of ``UNET_CHANNELS``; ``dropout`` the rate at the bottom (train only);
    ``head_activation`` the head ``activate=True`` applies (see the module docstring).
    """

    base_width: int
    depth: int
    in_channels: int
    use_batchnorm: bool
    dropout: float
    head_activation: str = "sigmoid"

    @nn.compact
    def __call__(self, x, train: bool = False, activate: bool = False):
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(f"UNet input must be (B, H, W, {self.in_channels}), got {x.shape}")
        f = 2 ** self.depth
        if x.shape[1] % f or x.shape[2] % f:
            raise ValueError(f"UNet input size {x.shape[1:3]} must be divisible by 2**depth = {f}")
        skips = []
        for i in range(self.depth):
            x = _ConvBlock(self.base_width * 2 ** i, self.use_batchnorm, name=f"down{i}")(x, train)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), strides=(2, 2))
        x = _ConvBlock(self.base_width * 2 ** self.depth, self.use_batchnorm, name="bottom")(x, train)
        x = nn.Dropout(self.dropout, deterministic=not train)(x)
        for i in reversed(range(self.depth)):
            w = self.base_width * 2 ** i
            x = nn.ConvTranspose(w, (2, 2), strides=(2, 2), name=f"upconv{i}")(x)
            x = jnp.concatenate([skips[i], x], -1)
            x = _ConvBlock(w, self.use_batchnorm, name=f"up{i}")(x, train)
        logits = nn.Conv(1, (1, 1), name="head")(x)[..., 0]
        return head(logits, self.head_activation) if activate else logits
