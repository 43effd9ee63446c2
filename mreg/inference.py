"""Trained networks loaded for inference: jitted ``localise`` and ``segment`` with their pre-processing.

``load_network(DIR)`` reads a checkpoint folder written by ``mreg train`` (``signature.json``,
``config.json``, ``best/<step>``) and keeps only what inference needs: the flax module, its
variables (the moving-average weights where the run kept them) and the pre-processing settings
of its training config. ``Localise`` and ``Segment`` then map a camera frame's arrays to the
network's answer, pre-processing and network compiled together:

- ``Localise(net)(rgb)``: rgb (H, W, 3) uint8 full colour image -> ROI centre (row, col) float32 in
  full-resolution pixels. The image is centre-cropped to the training ``data.crop_hw`` (the
  paper's 355x627), area-downscaled by ``data.downscale`` (rounded to uint8, as the training
  arrays were) and normalised; a centre c in the network's pixels is ``c * f + (f - 1) / 2 +
  crop origin`` in the image (``mreg.train.commands.prepare_localiser_arrays`` inverted).
- ``Segment(net)(xyz, valid, rgb, centre_rc)``: the ``crop`` x ``crop`` window of the frame
  centred at ``centre_rc`` (shifted to lie inside the image, ``mreg.data.transforms.crop``) ->
  (femur probability (crop, crop) float32, crop origin (row, col) int32). Pixels without valid
  depth get probability 0.

Shapes are fixed by the image size, so each compiles once per camera mode and never again.
``tta`` ("none", "h", "hv") averages over mirror images as ``mreg evaluate --config.eval.tta``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mreg import models
from mreg.data import transforms

class InferenceError(ValueError):
    """A checkpoint or an input that inference cannot use."""


@dataclasses.dataclass(frozen=True, eq=False)
class Network:
    """A trained network for inference: module, variables and its training config's pre-processing."""

    kind: str  # "localiser" | "segmenter"
    module: object  # flax.linen module
    variables: dict  # {"params": ..., "batch_stats": ...}
    config: object  # the training config (ConfigDict)
    path: str

    @property
    def in_channels(self):
        return int(getattr(self.module, "in_channels", 3))


def load_network(path_or_name, which="best"):
    """The trained network in a checkpoint folder or of that name under the models folder
    (``mreg.train.checkpoint.resolve_checkpoint``; see the module docstring)."""
    from mreg.train.checkpoint import CheckpointError, resolve_checkpoint
    from mreg.train.loop import load_trained

    try:
        ckpt = resolve_checkpoint(path_or_name)
    except CheckpointError as e:
        raise InferenceError(str(e)) from e
    try:
        task, state, cfg = load_trained(ckpt, which)
    except (CheckpointError, models.ModelMismatchError) as e:
        raise InferenceError(f"cannot load {ckpt}: {e}") from e
    variables = {"params": state.params}
    if state.batch_stats:
        variables["batch_stats"] = state.batch_stats
    return Network(kind=task.kind, module=task.model, variables=jax.device_get(variables), config=cfg, path=str(ckpt))


def _check_kind(net, kind):
    if net.kind != kind:
        raise InferenceError(f"{net.path} holds a {net.kind}, not a {kind}")


def _area_downscale(rgb, f):
    """(H, W, 3) uint8 -> (H // f, W // f, 3) float32 block means rounded to integers (uint8 values)."""
    if f == 1:
        return rgb.astype(jnp.float32)
    H, W, C = rgb.shape
    h, w = H // f, W // f
    x = rgb[:h * f, :w * f].astype(jnp.float32).reshape(h, f, w, f, C).mean((1, 3))
    return jnp.clip(jnp.round(x), 0, 255)


class Localise:
    """``Localise(net)(rgb) -> centre_rc`` (see the module docstring); jitted, one compile per image size."""

    def __init__(self, net, tta="none"):
        _check_kind(net, "localiser")
        from mreg.models.localiser import flip_average

        self.net = net
        self.crop_hw = tuple(int(x) for x in net.config.data.crop_hw)
        self.downscale = int(net.config.data.downscale)
        module, variables = net.module, net.variables
        apply = lambda x: module.apply(variables, x, train=False)[0]  # noqa: E731
        predict = apply if tta == "none" else (lambda x: flip_average(apply, x, tta))
        self._fn = jax.jit(lambda rgb: self._localise(predict, rgb))

    def _localise(self, predict, rgb):
        H, W = rgb.shape[:2]
        ch, cw = self.crop_hw
        if H < ch or W < cw:
            raise InferenceError(f"colour image {H}x{W} is smaller than the localiser's crop {ch}x{cw}")
        r0, c0 = (H - ch) // 2, (W - cw) // 2
        x = _area_downscale(rgb[r0:r0 + ch, c0:c0 + cw], self.downscale) / 255.0
        c = predict(models.normalise_rgb(x)[None])[0]
        f = self.downscale
        return c * f + (f - 1) / 2.0 + jnp.array([r0, c0], jnp.float32)

    def __call__(self, rgb):
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise InferenceError(f"localise needs an (H, W, 3) uint8 colour image, got {rgb.shape} {rgb.dtype}")
        return self._fn(rgb)


class Segment:
    """``Segment(net, crop)(xyz, valid, rgb, centre_rc) -> (prob, origin_rc)``; jitted (see the module docstring)."""

    def __init__(self, net, crop=None, tta="none"):
        _check_kind(net, "segmenter")
        self.net = net
        self.crop = int(crop or net.config.augment.crop_size)
        f = 2 ** int(net.module.depth)
        if self.crop % f:
            raise InferenceError(f"segmenter crop {self.crop} must be divisible by 2**depth = {f}")
        module, variables, channels = net.module, net.variables, net.in_channels
        prob_of = lambda x: jax.nn.sigmoid(module.apply(variables, x, train=False))  # noqa: E731
        predict = prob_of if tta == "none" else (lambda x: models.flip_average_prob(prob_of, x, tta))

        def segment(xyz, valid, rgb, median_mm):
            x = models.unet_input(xyz, valid, channels, transforms.to_float_rgb(rgb) if channels == 7 else None,
                              median_mm=median_mm)
            return jnp.where(valid, predict(x[None])[0], 0.0)

        self._fn = jax.jit(segment)

    def crop_origin(self, shape_hw, centre_rc):
        """(row, col) of the crop's top-left pixel: ``round(centre) - crop // 2``, shifted inside the image
        (``mreg.data.transforms.crop`` in clamp mode)."""
        H, W = shape_hw
        o = np.round(np.asarray(centre_rc, np.float32)).astype(np.int32) - self.crop // 2
        return np.clip(o, 0, [H - self.crop, W - self.crop]).astype(np.int32)

    def __call__(self, xyz, valid, rgb, centre_rc):
        valid = np.asarray(valid)
        H, W = valid.shape
        if H < self.crop or W < self.crop:
            raise InferenceError(f"frame {H}x{W} is smaller than the segmenter's {self.crop}x{self.crop} crop")
        o = self.crop_origin((H, W), centre_rc)
        win = np.s_[o[0]:o[0] + self.crop, o[1]:o[1] + self.crop]
        # the window is cut on the host (only the crop travels to the device) and its point median
        # taken there: a selection in NumPy costs a tenth of XLA's sort
        xyz_c, valid_c = np.ascontiguousarray(np.asarray(xyz)[win]), np.ascontiguousarray(valid[win])
        med = models.point_map_median(xyz_c, valid_c)
        return self._fn(xyz_c, valid_c, np.ascontiguousarray(np.asarray(rgb)[win]), med), o


WEIGHTINGS = ("probability", "uniform")


def crop_points(xyz, prob, origin_rc, size, stride=1, min_prob=0.5, weighting="probability"):
    """Points (n, 3) float32 and weights (n,) of a segmented crop: the crop's pixels (every ``stride``-th
    row and column), weight 0 where the probability is below ``min_prob``, else the probability
    (``weighting="probability"``, the paper's) or 1 (``"uniform"``: a binary mask). Fixed n =
    (size // stride)^2 for a given size, so the ICP compiles once. Works on NumPy or JAX arrays."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, not {weighting!r}")
    xp = jnp if isinstance(prob, jax.Array) else np
    r0, c0 = int(origin_rc[0]), int(origin_rc[1])
    pts = xyz[r0:r0 + size:stride, c0:c0 + size:stride].reshape(-1, 3)
    p = prob[::stride, ::stride].reshape(-1)
    return pts, xp.where(p >= min_prob, p if weighting == "probability" else xp.ones_like(p), 0.0)
