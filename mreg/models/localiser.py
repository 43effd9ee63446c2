"""ROI localiser (paper section II-B, Fig. 2), flax.linen.

AlexNet-like trunk: five convolutions (kernels 11-5-3-3-3, first stride 4, 'SAME' padding), each
followed by batch norm and ReLU, max-pools (3x3, stride 2, 'SAME') after the layers in
``pool_after``; then dropout, a 1x1 convolution to one channel, a softmax over all cells of the
map and the expectation of a *position weight map* that holds each cell's centre in input
pixels. The output is thus directly the ROI centre (row, col) in the input image's pixels
(for the paper's 355x627 input, rows 0..354, cols 0..626).

A cell's centre is the centre of its receptive field: for a layer with kernel k, stride s and
low-side padding p, output index o sits at input coordinate s*o + (k-1)/2 - p; the map composes
this through the stack (``position_map``), using the same 'SAME' padding rule as ``lax``.
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp
import flax.linen as nn

LOCALISER_INPUT_HW = (355, 627)
PAPER_WIDTHS = (96, 256, 384, 384, 256)
CPU_WIDTHS = (24, 64, 96, 96, 64)  # a CPU-sized trunk (experiments/bench_models.py times it)
KERNELS = (11, 5, 3, 3, 3)
STRIDES = (4, 1, 1, 1, 1)
POOL = (3, 2)  # window, stride
RGB_MEAN = 0.5
RGB_STD = 0.25


def normalise_rgb(rgb):
    """RGB uint8 or float in [0, 1], (..., H, W, 3) -> float32 (x - 0.5) / 0.25 (the network input)."""
    rgb = jnp.asarray(rgb)
    x = rgb.astype(jnp.float32) / 255.0 if rgb.dtype == jnp.uint8 else rgb.astype(jnp.float32)
    return (x - RGB_MEAN) / RGB_STD


def _same_out_and_pad(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return out, total // 2


def layer_geometry(pool_after):
    """(kernel, stride) of every spatial layer in order: convs and pools."""
    layers = []
    for i, (k, s) in enumerate(zip(KERNELS, STRIDES)):
        layers.append((k, s))
        if i in pool_after:
            layers.append(POOL)
    return layers


def position_map(height, width, pool_after):
    """(h, w, 2) float32 centres (row, col) in input pixels of the final feature map's cells."""
    coords = []
    for n in (height, width):
        a, b = 1.0, 0.0  # input coordinate = a * index + b
        size = n
        for k, s in layer_geometry(pool_after):
            size, p = _same_out_and_pad(size, k, s)
            b = b + a * ((k - 1) / 2.0 - p)
            a = a * s
        coords.append(a * np.arange(size) + b)
    r, c = np.meshgrid(coords[0], coords[1], indexing="ij")
    return np.stack([r, c], -1).astype(np.float32)


class Localiser(nn.Module):
    """ROI localiser: (B, H, W, 3) normalised RGB -> ((B, 2) centre (row, col) px, (B, h, w) heatmap).

    ``widths`` the five conv channel counts (``PAPER_WIDTHS`` = 96-256-384-384-256 as AlexNet;
    ``CPU_WIDTHS`` a CPU-sized one); ``dropout`` rate before the 1x1 conv (train only);
    ``pool_after`` the conv indices followed by a max-pool ((0, 1): final stride 16). A training
    run's values are its config's ``model`` block (experiments/configs/train_localiser.py).
    Call with ``train=True`` (and a 'dropout' rng, ``mutable=['batch_stats']``) to train.
    """

    widths: tuple
    dropout: float
    pool_after: tuple
    bn_momentum: float = 0.9

    @nn.compact
    def __call__(self, x, train: bool = False):
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"Localiser input must be (B, H, W, 3), got {x.shape}")
        if len(self.widths) != 5:
            raise ValueError(f"Localiser needs five conv widths, got {self.widths}")
        H, W = x.shape[1:3]
        for i, (c, k, s) in enumerate(zip(self.widths, KERNELS, STRIDES)):
            x = nn.Conv(c, (k, k), strides=(s, s), padding="SAME", use_bias=False, name=f"conv{i}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, name=f"bn{i}")(x)
            x = nn.relu(x)
            if i in self.pool_after:
                x = nn.max_pool(x, POOL[:1] * 2, strides=POOL[1:] * 2, padding="SAME")
        x = nn.Dropout(self.dropout, deterministic=not train)(x)
        logits = nn.Conv(1, (1, 1), name="score")(x)[..., 0]  # (B, h, w)
        B, h, w = logits.shape
        heat = nn.softmax(logits.reshape(B, h * w), axis=-1).reshape(B, h, w)
        pos = jnp.asarray(position_map(H, W, self.pool_after))
        if pos.shape[:2] != (h, w):  # guards the geometry formula against the real layer stack
            raise AssertionError(f"position map {pos.shape[:2]} != feature map {(h, w)}")
        centre = jnp.einsum("bhw,hwc->bc", heat, pos)
        return centre, heat


TTA_FLIPS = {"none": (), "h": ("h",), "hv": ("h", "v", "hv")}
"""Test-time augmentation: the mirror images averaged with the image itself (``flip_average``)."""


def flip_average(predict_rc, rgb, tta="hv"):
    """ROI centre (B, 2) (row, col) in input pixels averaged over the image and its mirror images.

    ``predict_rc`` maps (B, H, W, C) images to (B, 2) centres; ``tta`` a key of ``TTA_FLIPS``:
    "h" adds the horizontal mirror (2 passes), "hv" also the vertical one and both (4 passes).
    A mirrored image's prediction is mapped back (col -> W - 1 - col, row -> H - 1 - row; pixel
    centres at integer coordinates) before the mean. The localiser is trained with both flips,
    so each pass is an estimate of the same centre; a bias that flips with the image cancels.
    """
    if tta not in TTA_FLIPS:
        raise ValueError(f"tta must be one of {sorted(TTA_FLIPS)}, got {tta!r}")
    rgb = jnp.asarray(rgb)
    H, W = rgb.shape[1:3]
    preds = [jnp.asarray(predict_rc(rgb))]
    for f in TTA_FLIPS[tta]:
        x = rgb[:, ::-1] if "v" in f else rgb
        x = x[:, :, ::-1] if "h" in f else x
        p = jnp.asarray(predict_rc(x))
        row = (H - 1) - p[:, 0] if "v" in f else p[:, 0]
        col = (W - 1) - p[:, 1] if "h" in f else p[:, 1]
        preds.append(jnp.stack([row, col], -1))
    return jnp.mean(jnp.stack(preds), 0)

