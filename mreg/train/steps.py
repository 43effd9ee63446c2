"""Jitted train and eval steps for the segmenter (U-Net) and the localiser.

``make_task(cfg, n_train)`` turns a training config into a :class:`Task`: the flax model, the
optax optimizer, the loss and the batch preprocessing (augmentation runs in jitted JAX, keyed by
``fold_in(state.rng, state.step)``, so a step is a pure function of (state, batch)). Then

    state = init_state(task, seed)                      # TrainState
    train_step = make_train_step(task)                  # jitted (augment, then update), donates the state
    state, metrics = train_step(state, batch)           # metrics: loss, lr, grad_norm
    per_image = make_eval_step(task)(averaged(state), batch)  # dict of (B,) arrays

With ``train.ema_decay`` > 0 the state also carries a moving average of the weights
(``TrainState.ema``, updated after every step); ``mreg.train.state.averaged`` swaps it in for
evaluation, and the training loop validates, keeps the best checkpoint and reports the test
split on it.

Batches are dicts of arrays (see ``check_arrays`` for keys, dtypes and shapes):

- segmenter: ``xyz`` (B, S, S, 3) int16 in 0.1 mm (as stored) or float32 mm, ``valid`` (B, S, S)
  bool, ``label`` (B, S, S) femur mask (uint8 0/1, bool or float), and for a 7-channel U-Net
  ``rgb`` (B, S, S, 3) uint8, the colour crop registered to the point map. Training takes a random
  ``augment.crop_size`` crop plus flips / rot90 / scale (``augment_segmenter``; the colour moves
  with the pixels) and photometric jitter of the colour (``augment.photometric``); evaluation the
  central crop. All pixels of the crop count in the loss and the metrics.
- localiser: ``rgb`` (B, H, W, 3) uint8 at the network input size ``data.input_hw``,
  ``centre_rc`` (B, 2) float32 target (row, col) in those pixels. Training applies flips,
  photometric jitter and the random similarity warp (``augment_localiser``).

Optimizer: ``optax.inject_hyperparams(optax.adamw)`` (Adam with decoupled weight decay), whose
learning rate and weight decay live in the optimizer state (so a sweep vmaps over them),
chained with a schedule factor ('constant', 'cosine', optional linear warm-up) and optional
global-norm clipping before it.

Segmenter losses (``loss.kind``):

- ``'paper_mse'``: the paper's eq. 2, mean squared pixel error of the head output; the head is
  ReLU for the first ``loss.relu_pretrain_epochs`` epochs (pre-training), then sigmoid. The switch
  is a ``jnp.where`` on ``state.step < hparams['relu_pretrain_steps']``, so it is part of the
  state and survives resume.
- ``'bce_dice'``: ``bce_weight * BCE(logits) + dice_weight * (1 - soft Dice)`` (Dice per image,
  mean over the batch), sigmoid head throughout.

Localiser losses (``loss.kind``, in input pixels, mean over the batch):

- ``'sq_distance'``: the paper's squared distance ``||c_pred - c||^2``.
- ``'distance'``: the distance itself (smoothed at 0), the error the localiser is scored by.
- ``'distance_js'``: the distance plus ``loss.js_weight`` x the Jensen-Shannon divergence of the
  heatmap from a Gaussian of ``loss.js_sigma_px`` at the target (DSNT's regulariser); both
  weights live in ``hparams``, so a sweep vmaps over them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np
import jax
import jax.numpy as jnp
import optax

from mreg.metrics import localisation_error_px, segmentation_metrics
from mreg import models
from mreg.data import transforms
from mreg.train import losses
from mreg.train.state import TrainState, find_hyperparams

SEG_METRICS = ("weighted_iou", "weighted_pa", "iou", "pa", "precision", "recall")
LOC_METRICS = ("loc_error_px",)
SEG_LOSSES = ("paper_mse", "bce_dice")
XYZ_UNIT_MM = 0.1  # int16 point maps (mreg.data.dataset) are in 0.1 mm


class DataMismatchError(ValueError):
    """Arrays whose keys, dtypes or shapes do not match what the config expects."""


class TrainConfigError(ValueError):
    """A training config value that cannot be used."""


# ----------------------------------------------------------------------------- optimizer

def schedule_factor(kind, total_steps, warmup_steps=0, end_factor=0.0):
    """step -> multiplier of the base learning rate: 'constant' or 'cosine' (to ``end_factor``)."""
    total_steps = max(int(total_steps), 1)
    warmup_steps = int(warmup_steps)
    if kind == "constant":
        main = lambda s: jnp.ones((), jnp.float32)
    elif kind == "cosine":
        decay = max(total_steps - warmup_steps, 1)

        def main(s):
            t = jnp.clip((s - warmup_steps) / decay, 0.0, 1.0)
            return end_factor + (1.0 - end_factor) * 0.5 * (1.0 + jnp.cos(jnp.pi * t))
    else:
        raise TrainConfigError(f"optim.schedule must be 'constant' or 'cosine', got {kind!r}")
    if warmup_steps <= 0:
        return main
    return lambda s: jnp.where(s < warmup_steps, (s + 1) / warmup_steps, main(s)).astype(jnp.float32)


def make_optimizer(ocfg, total_steps):
    """adamw (learning_rate / weight_decay injected into the state) x schedule factor, from the
    ``optim`` block of a training config (``clip_norm`` 0 = no clipping)."""
    factor = schedule_factor(ocfg.schedule, total_steps, ocfg.warmup_steps, ocfg.end_factor)
    parts = []
    clip = float(ocfg.clip_norm)
    if clip > 0:
        parts.append(optax.clip_by_global_norm(clip))
    parts.append(optax.inject_hyperparams(optax.adamw)(
        learning_rate=float(ocfg.lr), b1=float(ocfg.b1), b2=float(ocfg.b2), weight_decay=float(ocfg.weight_decay)))
    parts.append(optax.scale_by_schedule(factor))
    return optax.chain(*parts), factor


def set_hyperparams(opt_state, **values):
    """Copy of ``opt_state`` with inject_hyperparams values replaced (e.g. learning_rate=...)."""
    def fix(node):
        if hasattr(node, "hyperparams") and hasattr(node, "_replace"):
            h = dict(node.hyperparams)
            for k, v in values.items():
                if k not in h:
                    raise KeyError(f"optimizer has no hyperparameter {k!r} (has {sorted(h)})")
                h[k] = jnp.asarray(v, h[k].dtype)
            return node._replace(hyperparams=h)
        return node
    return jax.tree_util.tree_map(fix, opt_state, is_leaf=lambda x: hasattr(x, "hyperparams"))


# ----------------------------------------------------------------------------- task

@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """Everything static about a training run (built once per config by ``make_task``)."""

    kind: str  # 'segmenter' | 'localiser'
    model: Any
    tx: Any
    lr_factor: Callable
    loss_kind: str
    hparams: dict  # initial float32 loss hyperparameters (see state.TrainState.hparams)
    augment: dict
    in_channels: int  # network input channels (3 for the localiser's RGB)
    monitor: str
    monitor_mode: str
    steps_per_epoch: int
    ema_decay: float  # > 0: keep a moving average of the weights (TrainState.ema)
    stored_size: int | None = None  # segmenter: side of the stored crops (None for the localiser)
    crop_size: int | None = None  # segmenter: network input side
    input_hw: tuple | None = None  # localiser: network input (H, W) (None for the segmenter)

    def input_shape(self, batch=1):
        if self.kind == "segmenter":
            return (batch, self.crop_size, self.crop_size, self.in_channels)
        return (batch,) + tuple(self.input_hw) + (3,)

    @property
    def uses_rgb(self):
        """A segmenter that also sees the colour crop (7 input channels)."""
        return self.kind == "segmenter" and self.in_channels == 7

    @property
    def input_keys(self):
        """The batch keys the steps read."""
        if self.kind == "segmenter":
            return ("xyz", "valid", "label") + (("rgb",) if self.uses_rgb else ())
        return ("rgb", "centre_rc")

    @property
    def metric_names(self):
        return SEG_METRICS if self.kind == "segmenter" else LOC_METRICS


def _loss_hparams(cfg, kind, steps_per_epoch):
    """(loss kind, initial loss hyperparameters) of the config's ``loss`` block."""
    loss_kind = cfg.loss.kind
    if kind == "segmenter":
        if loss_kind not in SEG_LOSSES:
            raise TrainConfigError(f"segmenter loss.kind must be one of {SEG_LOSSES}, got {loss_kind!r}")
        pre = int(cfg.loss.relu_pretrain_epochs) * steps_per_epoch if loss_kind == "paper_mse" else 0
        hp = {"relu_pretrain_steps": pre, "bce_weight": float(cfg.loss.bce_weight),
              "dice_weight": float(cfg.loss.dice_weight)}
    else:
        if loss_kind not in losses.LOCALISER_LOSSES:
            raise TrainConfigError(f"localiser loss.kind must be one of {losses.LOCALISER_LOSSES}, got {loss_kind!r}")
        hp = {}
        if loss_kind == "distance_js":
            hp = {"js_weight": float(cfg.loss.js_weight), "js_sigma_px": float(cfg.loss.js_sigma_px)}
    return loss_kind, {k: np.float32(v) for k, v in hp.items()}


def _input_fields(cfg, kind):
    """The Task fields that fix the network input: the segmenter's crop sizes and channels, the
    localiser's input size (``augment.crop_size`` 0 or None: the whole stored crop)."""
    if kind == "segmenter":
        stored = int(cfg.data.stored_size)
        return {"stored_size": stored, "crop_size": int(cfg.augment.crop_size or stored),
                "in_channels": int(cfg.model.in_channels)}
    return {"input_hw": tuple(int(n) for n in cfg.data.input_hw), "in_channels": 3}


def make_task(cfg, n_train=None):
    """Task from a training config (see mreg/configs/train_*.py; every key read is required);
    ``n_train`` training samples set the steps per epoch (for the schedule and the ReLU
    pre-training length)."""
    kind = cfg.task
    if kind not in ("segmenter", "localiser"):
        raise TrainConfigError(f"config 'task' must be 'segmenter' or 'localiser', got {kind!r}")
    mcfg = cfg.model.to_dict()
    want = "unet" if kind == "segmenter" else "localiser"
    if mcfg["architecture"] != want:
        raise TrainConfigError(f"task {kind!r} needs model.architecture {want!r}, got {mcfg['architecture']!r}")
    model = models.build_model(mcfg)
    bs = int(cfg.train.batch_size)
    n_train = int(n_train) if n_train else bs
    spe = max(n_train // bs, 1)
    tx, factor = make_optimizer(cfg.optim, spe * int(cfg.train.epochs))
    loss_kind, hp = _loss_hparams(cfg, kind, spe)
    monitor, mode = cfg.train.monitor, cfg.train.monitor_mode
    if mode not in ("max", "min"):
        raise TrainConfigError(f"train.monitor_mode must be 'max' or 'min', got {mode!r}")
    ema_decay = float(cfg.train.ema_decay)
    if not 0.0 <= ema_decay < 1.0:
        raise TrainConfigError(f"train.ema_decay must be in [0, 1), got {ema_decay}")
    names = SEG_METRICS if kind == "segmenter" else LOC_METRICS
    if monitor not in names:
        raise TrainConfigError(f"train.monitor {monitor!r} is not a {kind} metric (one of {names})")
    task = Task(kind=kind, model=model, tx=tx, lr_factor=factor, loss_kind=loss_kind, hparams=hp,
                augment=cfg.augment.to_dict(), monitor=monitor, monitor_mode=mode, steps_per_epoch=spe,
                ema_decay=ema_decay, **_input_fields(cfg, kind))
    if kind == "segmenter":
        f = 2 ** int(model.depth)
        if task.crop_size % f:
            raise TrainConfigError(f"augment.crop_size {task.crop_size} must be divisible by 2**model.depth = {f}")
    return task


def check_arrays(task, arrays, what="dataset"):
    """Raise DataMismatchError unless ``arrays`` hold the keys/dtypes/shapes ``task`` expects."""
    def need(key, dtypes, tail):
        if key not in arrays:
            raise DataMismatchError(f"{what} has no {key!r} array (has {sorted(arrays)})")
        a = arrays[key]
        if np.dtype(a.dtype) not in [np.dtype(d) for d in dtypes]:
            raise DataMismatchError(f"{what} {key!r} has dtype {np.dtype(a.dtype)}, expected one of "
                                    f"{[str(np.dtype(d)) for d in dtypes]}")
        if a.ndim != 1 + len(tail) or any(t is not None and s != t for s, t in zip(a.shape[1:], tail)):
            exp = "(N, " + ", ".join("?" if t is None else str(t) for t in tail) + ")"
            raise DataMismatchError(f"{what} {key!r} has shape {tuple(a.shape)}, expected {exp} for this config")
        return a
    if task.kind == "segmenter":
        S = task.stored_size
        xyz = need("xyz", (np.int16, np.float32), (S, S, 3))
        need("valid", (np.bool_,), (S, S))
        need("label", (np.uint8, np.bool_, np.float32), (S, S))
        if task.uses_rgb:
            need("rgb", (np.uint8,), (S, S, 3))
        if task.crop_size > S:
            raise DataMismatchError(f"augment.crop_size {task.crop_size} exceeds the stored size {S}")
        n = xyz.shape[0]
        keys = task.input_keys
    else:
        H, W = task.input_hw
        rgb = need("rgb", (np.uint8,), (H, W, 3))
        need("centre_rc", (np.float32, np.float64), (2,))
        n = rgb.shape[0]
        keys = ("rgb", "centre_rc")
    for k in keys:
        if arrays[k].shape[0] != n:
            raise DataMismatchError(f"{what} {k!r} has {arrays[k].shape[0]} samples, {keys[0]!r} has {n}")
    if n == 0:
        raise DataMismatchError(f"{what} is empty")
    return n


# ----------------------------------------------------------------------------- state

def init_state(task, seed, lr=None, weight_decay=None, hparams=None):
    """Fresh TrainState; ``seed`` int (or traced int, for vmapped sweeps) seeds init and the step rng.

    ``lr`` / ``weight_decay`` override the optimizer's injected values, ``hparams`` the loss ones.
    """
    key = jax.random.PRNGKey(seed)
    k_init, k_drop, k_rng = jax.random.split(key, 3)
    variables = task.model.init({"params": k_init, "dropout": k_drop},
                                jnp.zeros(task.input_shape(1), jnp.float32), train=False)
    params = variables["params"]
    batch_stats = variables.get("batch_stats", {})
    opt_state = task.tx.init(params)
    over = {}
    if lr is not None:
        over["learning_rate"] = lr
    if weight_decay is not None:
        over["weight_decay"] = weight_decay
    if over:
        opt_state = set_hyperparams(opt_state, **over)
    hp = {k: jnp.asarray(v, jnp.float32) for k, v in task.hparams.items()}
    for k, v in (hparams or {}).items():
        if k not in hp:
            raise TrainConfigError(f"unknown loss hyperparameter {k!r} (known: {sorted(hp)})")
        hp[k] = jnp.asarray(v, jnp.float32)
    ema = None
    if task.ema_decay > 0:  # copies: the state is donated, and a buffer may be donated only once
        ema = jax.tree_util.tree_map(jnp.copy, {"params": params, "batch_stats": batch_stats})
    return TrainState(params=params, batch_stats=batch_stats, opt_state=opt_state,
                      step=jnp.zeros((), jnp.int32), rng=k_rng, hparams=hp, ema=ema)


# ----------------------------------------------------------------------------- inputs

def _segmenter_inputs(task, batch, key, train):
    xyz = batch["xyz"]
    xyz = xyz.astype(jnp.float32) * XYZ_UNIT_MM if xyz.dtype == jnp.int16 else xyz.astype(jnp.float32)
    sample = {"xyz": xyz, "valid": batch["valid"].astype(bool), "label": jax.vmap(transforms.femur_target)(batch["label"])}
    if task.uses_rgb:
        sample["rgb"] = transforms.to_float_rgb(batch["rgb"])
    if train:
        aug = dict(task.augment)
        aug["crop_size"] = task.crop_size
        keys = jax.random.split(key, xyz.shape[0])
        jitter = task.uses_rgb and aug["photometric"]

        def one(s, k):
            s = transforms.augment_segmenter(s, k, aug)  # the colour crop moves with the pixels
            if jitter:  # and gets the localiser's photometric jitter
                s["rgb"] = transforms.photometric_jitter(s["rgb"], jax.random.fold_in(k, 1), aug["brightness"],
                                                aug["contrast"], aug["saturation"])
            return s
        sample = jax.vmap(one)(sample, keys)
    else:
        S, c = xyz.shape[1], task.crop_size
        o = (S - c) // 2
        sample = {k: v[:, o:o + c, o:o + c] for k, v in sample.items()}
    x = models.unet_input(sample["xyz"], sample["valid"], task.in_channels, sample.get("rgb"))
    return x, sample["label"]


def _localiser_inputs(task, batch, key, train):
    rgb, c = batch["rgb"], batch["centre_rc"].astype(jnp.float32)
    if train:
        keys = jax.random.split(key, rgb.shape[0])
        rgb, c = jax.vmap(lambda r, cc, k: transforms.augment_localiser(r, cc, k, task.augment))(rgb, c, keys)
    else:
        rgb = transforms.to_float_rgb(rgb)
    return models.normalise_rgb(rgb), c


def prepare_inputs(task, batch, key, train):
    """(network input, target) of a batch; augmented when ``train``."""
    fn = _segmenter_inputs if task.kind == "segmenter" else _localiser_inputs
    return fn(task, batch, key, train)


# ----------------------------------------------------------------------------- losses

def segmenter_prob(logits, step, relu_pretrain_steps):
    """Head output as a probability: clipped ReLU during pre-training, sigmoid after."""
    return jnp.where(step < relu_pretrain_steps, jnp.clip(jax.nn.relu(logits), 0.0, 1.0),
                     jax.nn.sigmoid(logits))


def segmenter_loss(kind, logits, target, hparams, step):
    """Scalar loss of (B, H, W) logits against a (B, H, W) float mask (``mreg.train.losses``)."""
    if kind == "paper_mse":  # eq. 2 on the ReLU head during pre-training, the sigmoid head after
        return jnp.where(step < hparams["relu_pretrain_steps"],
                         losses.mse_pixel_loss(jax.nn.relu(logits), target),
                         losses.mse_pixel_loss(jax.nn.sigmoid(logits), target))
    return (hparams["bce_weight"] * losses.bce_with_logits(logits, target)
            + hparams["dice_weight"] * losses.soft_dice_loss(jax.nn.sigmoid(logits), target))


def localiser_loss(task, out, target_rc, hparams):
    """Scalar localiser loss of the network output ``out`` = (centre (B, 2), heatmap (B, h, w))
    against (B, 2) target centres, in input pixels: the paper's squared distance (px^2), the
    distance (px), or the distance plus ``js_weight`` x the heatmap's JS divergence from a
    Gaussian of ``js_sigma_px`` at the target (``mreg.train.losses``)."""
    centre, heat = out
    if task.loss_kind == "sq_distance":
        return losses.localiser_loss(centre, target_rc)
    loss = losses.localiser_distance_loss(centre, target_rc)
    if task.loss_kind == "distance_js":
        pos = jnp.asarray(models.position_map(*task.input_hw, task.model.pool_after))
        loss = loss + hparams["js_weight"] * losses.heatmap_js_loss(heat, pos, target_rc, hparams["js_sigma_px"])
    return loss


def _apply(task, params, batch_stats, x, train, rng=None):
    variables = {"params": params}
    if batch_stats:
        variables["batch_stats"] = batch_stats
    if train:
        out, upd = task.model.apply(variables, x, train=True, rngs={"dropout": rng}, mutable=["batch_stats"])
        return out, upd.get("batch_stats", batch_stats)
    return task.model.apply(variables, x, train=False), batch_stats


# ----------------------------------------------------------------------------- steps

def ema_update(decay, step, ema, params, batch_stats):
    """Moving average after optimizer step ``step`` (1, 2, ...): weight ``min(decay, (1 + step) /
    (10 + step))`` on the old average, so early averages are not dominated by the initial weights."""
    d = jnp.minimum(jnp.float32(decay), (1.0 + step) / (10.0 + step)).astype(jnp.float32)
    new = {"params": params, "batch_stats": batch_stats}
    return jax.tree_util.tree_map(lambda e, p: d * e + (1.0 - d) * p, ema, new)


def augment_step(task, state, batch):
    """The inputs of one optimizer step: (network input, target, dropout key), augmented with
    ``fold_in(state.rng, state.step)`` (not jitted; see ``make_train_step``)."""
    k_aug, k_drop = jax.random.split(state.step_key())
    x, target = prepare_inputs(task, batch, k_aug, train=True)
    return x, target, k_drop


def update_step(task, state, x, target, k_drop):
    """The optimizer step on prepared inputs (``augment_step``). Returns (state, metrics)."""
    def loss_fn(params):
        out, new_bs = _apply(task, params, state.batch_stats, x, True, k_drop)
        if task.kind == "segmenter":
            loss = segmenter_loss(task.loss_kind, out, target, state.hparams, state.step)
        else:
            loss = localiser_loss(task, out, target, state.hparams)
        return loss, new_bs

    (loss, new_bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = task.tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    lr = find_hyperparams(state.opt_state)["learning_rate"] * task.lr_factor(state.step)
    metrics = {"loss": loss, "lr": lr, "grad_norm": optax.tree.norm(grads)}
    ema = state.ema
    if ema is not None:
        ema = ema_update(task.ema_decay, state.step + 1, ema, params, new_bs)
    return state.replace(params=params, batch_stats=new_bs, opt_state=opt_state,
                         step=state.step + 1, ema=ema), metrics


def train_step(task, state, batch):
    """One optimizer step, ``update_step(augment_step(...))`` (not jitted; see ``make_train_step``).
    Returns (state, metrics)."""
    return update_step(task, state, *augment_step(task, state, batch))


def eval_step(task, state, batch, tta="none"):
    """Per-image metrics (dict of (B,) arrays) on un-augmented inputs, plus the network output.

    ``tta``: test-time flips ("none", "h", "hv"; ``mreg.models.localiser.TTA_FLIPS``), the
    outputs of the input's mirror images mapped back and averaged (``flip_average_prob`` for
    the segmenter, ``flip_average`` for the localiser)."""
    x, target = prepare_inputs(task, batch, state.rng, train=False)
    net = lambda xi: _apply(task, state.params, state.batch_stats, xi, False)[0]
    if task.kind == "segmenter":
        prob_of = lambda xi: segmenter_prob(net(xi), state.step, state.hparams["relu_pretrain_steps"])
        prob = prob_of(x) if tta == "none" else models.flip_average_prob(prob_of, x, tta)
        m = segmentation_metrics(prob, target)
        res = {k: m[k] for k in SEG_METRICS}
        res["loss"] = jnp.mean((prob - target) ** 2, axis=(1, 2))
        return res, prob
    from mreg.models.localiser import flip_average

    centre = net(x)[0] if tta == "none" else flip_average(lambda xi: net(xi)[0], x, tta)
    err = localisation_error_px(centre, target)
    return {"loc_error_px": err, "loss": err ** 2}, centre


def make_train_step(task, donate=True):
    """``train_step`` as two jitted calls, ``augment_step`` then ``update_step`` (the state
    donated to the second). Same function as ``jit(train_step)``; two programs because XLA's CPU
    backend, compiling both as one, schedules the random warp's gathers badly against the
    network (the localiser step's times: docs/results.md)."""
    aug = jax.jit(lambda state, batch: augment_step(task, state, batch))
    upd = jax.jit(lambda state, x, target, k: update_step(task, state, x, target, k),
                  donate_argnums=(0,) if donate else ())

    def step(state, batch):
        return upd(state, *aug(state, batch))
    return step


def make_eval_step(task, tta="none"):
    """``jit(eval_step)`` returning only the per-image metrics (``tta``: see ``eval_step``)."""
    return jax.jit(lambda state, batch: eval_step(task, state, batch, tta)[0])

