"""Networks (flax.linen): the RGB ROI localiser and the point-map U-Net segmenter.

``build_model(cfg)`` makes either from a config mapping (``architecture`` = 'localiser' or
'unet' plus that module's fields: the ``model`` block of a training config); ``model_signature`` is the architecture/width dict stored with
a checkpoint and ``check_signature`` compares two of them with an error naming the mismatch.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import jax

from mreg.models.localiser import (CPU_WIDTHS, LOCALISER_INPUT_HW, PAPER_WIDTHS, Localiser,
                                   normalise_rgb, position_map)
from mreg.models.unet import (CPU_UNET, PAPER_UNET, POINT_SCALE_MM, UNET_CHANNELS, UNet, point_map_median,
                              flip_average_prob, head, normalise_point_map, unet_input)


class ModelMismatchError(ValueError):
    """A checkpoint or config whose architecture/width does not match the expected one."""


_SIGNATURE_FIELDS = {
    "unet": ("base_width", "depth", "in_channels", "use_batchnorm"),
    "localiser": ("widths", "pool_after"),
}
_MODULES = {"unet": UNet, "localiser": Localiser}


def _plain(v):
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def param_count(params):
    """Number of scalars in a parameter pytree."""
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(params)))


def init_variables(model, key, input_shape):
    """Jitted ``model.init`` on zeros of ``input_shape``: {'params', 'batch_stats'}.

    ``key`` an int seed or a PRNG key. An int seed makes an 'rbg' key: XLA's CPU backend compiles
    the default threefry generator slowly (seconds per parameter tensor), 'rbg' in a fraction. Pass an explicit ``jax.random.PRNGKey`` where bit-exact
    threefry behaviour is wanted (e.g. initialising inside a vmapped sweep).
    """
    if isinstance(key, (int, np.integer)):
        key = jax.random.key(int(key), impl="rbg")
    x = jax.numpy.zeros(tuple(input_shape), jax.numpy.float32)
    return dict(jax.jit(model.init)(key, x))


def build_model(cfg):
    """Localiser or UNet from a mapping with ``architecture`` and the module's fields.

    Every field without a module default (the shape, channels, dropout) is required; a missing or
    unknown field is a ModelMismatchError naming it.
    """
    cfg = dict(cfg)
    arch = cfg.pop("architecture", None)
    if arch not in _MODULES:
        raise ModelMismatchError(f"unknown architecture {arch!r}; known: {sorted(_MODULES)}")
    cls = _MODULES[arch]
    fields = {n: f for n, f in cls.__dataclass_fields__.items() if n not in ("parent", "name")}
    unknown = sorted(set(cfg) - set(fields))
    missing = [n for n, f in fields.items() if n not in cfg and f.default is dataclasses.MISSING]
    if unknown or missing:
        raise ModelMismatchError(f"{arch} model config: unknown fields {unknown}, missing fields {missing} "
                                 f"(fields: {sorted(fields)})")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})


def model_signature(model_or_cfg):
    """JSON-able dict {'architecture', <shape-defining fields>} of a module or a config mapping."""
    if isinstance(model_or_cfg, (UNet, Localiser)):
        model = model_or_cfg
    else:
        model = build_model(model_or_cfg)
    arch = "unet" if isinstance(model, UNet) else "localiser"
    sig = {"architecture": arch}
    sig.update({f: _plain(getattr(model, f)) for f in _SIGNATURE_FIELDS[arch]})
    return sig


def check_signature(expected, found, what="checkpoint"):
    """Raise ModelMismatchError naming every field where ``found`` differs from ``expected``."""
    keys = sorted(set(expected) | set(found))
    diffs = [f"{k}: expected {_plain(expected.get(k))!r}, {what} has {_plain(found.get(k))!r}"
             for k in keys if _plain(expected.get(k)) != _plain(found.get(k))]
    if diffs:
        raise ModelMismatchError(f"{what} does not match the model: " + "; ".join(diffs))


__all__ = [
    "Localiser", "UNet", "build_model", "init_variables", "model_signature", "check_signature", "param_count",
    "ModelMismatchError", "normalise_point_map", "unet_input", "normalise_rgb", "position_map",
    "head", "LOCALISER_INPUT_HW", "PAPER_WIDTHS", "CPU_WIDTHS", "PAPER_UNET", "CPU_UNET",
    "POINT_SCALE_MM", "UNET_CHANNELS", "flip_average_prob", "point_map_median",
]
