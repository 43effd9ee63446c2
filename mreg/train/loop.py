"""The training loop: epochs, seeded data order, validation, early stopping, checkpoints, logs.

``train(cfg, data, out_dir)`` trains ``cfg.task`` ('segmenter' | 'localiser') on
``data = {'train': arrays, 'val': arrays, 'test': arrays}`` (dicts of NumPy arrays, see
``mreg.train.steps.check_arrays``) and writes into ``out_dir``:

- ``metrics.jsonl``   one JSON object a line: ``{"event": "train", "step", "epoch", "loss", "lr",
                      "grad_norm"}`` every ``train.log_every_steps``, ``{"event": "val", "epoch",
                      "step", <metric means>}`` after each epoch, ``{"event": "resume", "step"}``
- ``checkpoints/``    see ``mreg.train.checkpoint`` (latest for resume, best by validation)

and returns the results dict (test metrics of the best checkpoint, means over images, plus SDs
and bookkeeping). Determinism: the order of epoch ``e`` is ``default_rng([data_seed, e])``'s
permutation and step ``s`` draws its dropout/augmentation from ``fold_in(rng, s)``, so a run
resumed from a checkpoint replays exactly what the uninterrupted run would have done.

``train`` reads top to bottom as its steps: the settings (``LoopSettings``), the splits checked
(``_check_splits``), the state to start from (``_initial_state``: fresh, resumed or fine-tuned),
then per epoch ``_train_epoch`` and ``_validate_epoch`` (best checkpoint, early stopping), and
the best state's test metrics (``_test_best``, ``_results``).

Localiser errors are reported in *original image* pixels: ``loc_error_px_*`` =
``data.downscale`` x the error in network-input pixels (``loc_error_input_px_*``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp
from tqdm.auto import tqdm

from mreg import metrics
from mreg.config import to_dict
from mreg.train import checkpoint
from mreg.train import steps
from mreg.train.state import averaged


def epoch_order(n, seed, epoch, shuffle=True):
    """Sample order of one epoch: a pure function of (seed, epoch)."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([int(seed), int(epoch)]).permutation(n)


def batches_from_arrays(arrays, batch_size, seed=0, epoch=0, shuffle=True, drop_remainder=True,
                        start_batch=0, keys=None):
    """Yield ``(batch, n_real)`` from a dict of equal-length arrays.

    Order ``epoch_order(n, seed, epoch, shuffle)``; batches ``start_batch`` onwards (resume).
    With ``drop_remainder`` the last partial batch is dropped (training); otherwise it is padded
    to ``batch_size`` by repeating its last sample and ``n_real`` says how many rows are real
    (static shapes for jit). ``keys`` restricts the arrays passed on.
    """
    keys = tuple(keys or arrays)
    n = len(arrays[keys[0]])
    order = epoch_order(n, seed, epoch, shuffle)
    nb = n // batch_size if drop_remainder else math.ceil(n / batch_size)
    for b in range(int(start_batch), nb):
        idx = order[b * batch_size:(b + 1) * batch_size]
        n_real = len(idx)
        if n_real < batch_size:
            idx = np.concatenate([idx, np.repeat(idx[-1:], batch_size - n_real)])
        yield {k: np.asarray(arrays[k][idx]) for k in keys}, n_real


def evaluate_arrays(task, eval_fn, state, arrays, batch_size, put=None):
    """Per-image metrics over a whole split: dict name -> (N,) NumPy array (data order)."""
    out = {}
    for batch, n_real in batches_from_arrays(arrays, batch_size, shuffle=False, drop_remainder=False,
                                             keys=task.input_keys):
        m = eval_fn(state, put(batch) if put else batch)
        for k, v in m.items():
            out.setdefault(k, []).append(np.asarray(v)[:n_real])
    return {k: np.concatenate(v) for k, v in out.items()}


def summarize_task(task, per_image, downscale=1.0):
    """results dict from per-image metrics: means (and ``_sd``) over images, paper key names."""
    if task.kind == "segmenter":
        s = metrics.summarize({k: per_image[k] for k in steps.SEG_METRICS})
        return s
    err = np.asarray(per_image["loc_error_px"], np.float64)
    s = metrics.summarize({"loc_error_px": err * downscale, "loc_error_input_px": err})
    return {"loc_error_px_mean": s["loc_error_px"], "loc_error_px_sd": s["loc_error_px_sd"],
            "loc_error_input_px_mean": s["loc_error_input_px"],
            "loc_error_input_px_sd": s["loc_error_input_px_sd"], "n_images": s["n_images"]}


def monitor_value(task, summary):
    return summary[task.monitor] if task.monitor in summary else summary[task.monitor + "_mean"]


def _better(task, new, old):
    if old is None:
        return True
    return new > old if task.monitor_mode == "max" else new < old


class _Log:
    def __init__(self, path):
        self.f = open(path, "a")

    def __call__(self, **rec):
        self.f.write(json.dumps(rec, default=float) + "\n")
        self.f.flush()

    def close(self):
        self.f.close()


_STEP_CACHE = {}


def _cached_task_and_steps(cfg, n_train):
    """make_task + jitted steps, memoised on (config, n_train) so repeated runs (resume, tests)
    reuse the compiled steps."""
    key = (json.dumps(to_dict(cfg), sort_keys=True, default=str), int(n_train))
    if key not in _STEP_CACHE:
        if len(_STEP_CACHE) > 8:
            _STEP_CACHE.clear()
        task = steps.make_task(cfg, n_train)
        _STEP_CACHE[key] = (task, _step_fns(task, cfg))
    return _STEP_CACHE[key]


class Steps(NamedTuple):
    """The jitted steps of a run and how a batch and a state are put on the devices."""

    train: Callable  # (state, batch) -> (state, metrics)
    eval: Callable  # (state, batch) -> per-image metrics
    put_batch: Callable
    put_state: Callable


def _step_fns(task, cfg):
    """Steps on a single device, or data-parallel (``train.data_parallel``)."""
    if cfg.train.data_parallel:
        from mreg.train import parallel

        mesh = parallel.make_mesh()
        ts, es = parallel.make_sharded_steps(task, mesh)
        return Steps(ts, es, lambda b: parallel.shard_batch(b, mesh), lambda s: parallel.replicate(s, mesh))
    ident = lambda x: x
    return Steps(steps.make_train_step(task), steps.make_eval_step(task), ident, ident)


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """The ``train`` block's loop settings (and ``data.downscale``), read once from a config."""

    batch_size: int
    eval_batch_size: int
    epochs: int
    patience: int  # epochs without improvement before stopping; 0 = never stop early
    data_seed: int
    ckpt_every_steps: int  # also save ``latest`` every this many steps; 0 = after each epoch only
    log_every_steps: int
    downscale: float  # localiser: full-resolution pixels per network-input pixel

    @classmethod
    def from_config(cls, cfg):
        s = cls(batch_size=int(cfg.train.batch_size), eval_batch_size=int(cfg.train.eval_batch_size),
                epochs=int(cfg.train.epochs), patience=int(cfg.train.patience), data_seed=int(cfg.train.data_seed),
                ckpt_every_steps=int(cfg.train.ckpt_every_steps), log_every_steps=int(cfg.train.log_every_steps),
                downscale=float(cfg.data.downscale))
        if s.log_every_steps < 1:
            raise steps.TrainConfigError(f"train.log_every_steps must be >= 1, got {s.log_every_steps}")
        return s


def _fresh_meta():
    """The loop's bookkeeping saved with every checkpoint (see mreg.train.checkpoint)."""
    return {"epochs_done": 0, "history": [], "best": None, "best_epoch": None, "bad_epochs": 0,
            "stopped_early": False, "train_seconds": 0.0}


def _check_splits(task, data, batch_size):
    """Number of training samples, after checking every split against ``task``."""
    for name in ("train", "val", "test"):
        if name not in data:
            raise steps.DataMismatchError(f"data has no {name!r} split (has {sorted(data)})")
    n_train = steps.check_arrays(task, data["train"], "train split")
    steps.check_arrays(task, data["val"], "val split")
    steps.check_arrays(task, data["test"], "test split")
    if n_train < batch_size:
        raise steps.DataMismatchError(f"train split has {n_train} samples, fewer than batch_size {batch_size}")
    return n_train


def _initial_state(cfg, task, ckpt, log, resume):
    """(state, meta) to start from: ``latest`` when resuming, else fresh weights (or ``train.init_from``'s)."""
    state = steps.init_state(task, int(cfg.seed))
    if resume and ckpt.latest_step() is not None:
        state, meta = ckpt.restore(state)
        log(event="resume", step=int(state.step))
        return state, meta
    if cfg.train.init_from:
        state = init_from_trained(state, str(cfg.train.init_from))
        log(event="init_from", checkpoint=str(cfg.train.init_from))
    return state, _fresh_meta()


def _train_epoch(task, step_fns, state, data, epoch, settings, ckpt, log, meta, t_start, progress, stop_after_steps):
    """One epoch of optimizer steps (from where ``state`` stands in it). Returns (state, step at
    which ``stop_after_steps`` interrupted it, else None)."""
    spe = task.steps_per_epoch
    step = int(state.step)
    start_batch = step - epoch * spe
    bar = tqdm(total=spe, initial=start_batch, desc=f"{task.kind} epoch {epoch + 1}/{settings.epochs}",
               disable=not progress, leave=False)
    try:
        for batch, _ in batches_from_arrays(data["train"], settings.batch_size, settings.data_seed, epoch, True,
                                            True, start_batch, task.input_keys):
            state, m = step_fns.train(state, step_fns.put_batch(batch))
            step += 1  # counted here: int(state.step) would wait for the step to finish
            bar.update(1)
            if step % settings.log_every_steps == 0 or step == 1:
                mm = {k: float(v) for k, v in m.items()}
                bar.set_postfix(loss=f"{mm['loss']:.4g}")
                log(event="train", step=step, epoch=epoch, **mm)
            if stop_after_steps is not None and step >= stop_after_steps:
                return state, step
            if settings.ckpt_every_steps and step % settings.ckpt_every_steps == 0:
                meta["train_seconds"] = time.perf_counter() - t_start
                ckpt.save_latest(state, meta)
    finally:
        bar.close()
    return state, None


def _split_summary(task, step_fns, state, data, split, settings):
    """Metric summary (``summarize_task``) of ``state`` on one split."""
    per = evaluate_arrays(task, step_fns.eval, state, data[split], settings.eval_batch_size, step_fns.put_batch)
    return summarize_task(task, per, settings.downscale)


def _validate_epoch(task, step_fns, state, data, epoch, settings, ckpt, log, meta, t_start):
    """Validate the moving-average weights after ``epoch``, update ``meta`` (best, patience) and
    save ``best`` (when improved) and ``latest``."""
    val = _split_summary(task, step_fns, averaged(state), data, "val", settings)
    v = float(monitor_value(task, val))
    if not np.isfinite(v):
        raise FloatingPointError(f"validation {task.monitor} is {v} after epoch {epoch + 1}")
    improved = _better(task, v, meta["best"])
    meta["history"].append({"epoch": epoch + 1, "step": int(state.step), task.monitor: v})
    meta["epochs_done"] = epoch + 1
    if improved:
        meta.update(best=v, best_epoch=epoch + 1, bad_epochs=0)
    else:
        meta["bad_epochs"] += 1
    if settings.patience and meta["bad_epochs"] >= settings.patience:
        meta["stopped_early"] = True
    meta["train_seconds"] = time.perf_counter() - t_start
    log(event="val", epoch=epoch + 1, step=int(state.step), improved=improved, **val)
    if improved:
        ckpt.save_best(state, meta)
    ckpt.save_latest(state, meta)


def _test_best(task, step_fns, state, data, settings, ckpt):
    """(best state, its test and validation summaries on the averaged weights, its test summary
    on the raw weights or None without averaging)."""
    best_state, _ = ckpt.restore(state, which="best")
    best_state = step_fns.put_state(best_state)
    test = _split_summary(task, step_fns, averaged(best_state), data, "test", settings)
    val = _split_summary(task, step_fns, averaged(best_state), data, "val", settings)
    raw = _split_summary(task, step_fns, best_state, data, "test", settings) if best_state.ema is not None else None
    return best_state, test, val, raw


def _results(task, state, best_state, meta, test, val_best, test_raw, data, out):
    """The results dict of a finished run (see the module docstring)."""
    keys = task.input_keys
    results = dict(test)
    results.update({
        "task": task.kind, "monitor": task.monitor, "best_val": meta["best"], "best_epoch": meta["best_epoch"],
        "epochs_run": meta["epochs_done"], "stopped_early": meta["stopped_early"], "steps": int(state.step),
        "best_step": int(best_state.step), "train_seconds": round(float(meta["train_seconds"]), 2),
        "n_train": len(data["train"][keys[0]]), "n_val": len(data["val"][keys[0]]),
        "n_test": len(data["test"][keys[0]]),
        "val": {k: val_best[k] for k in val_best if not k.endswith("_sd")},
        "param_count": _param_count(best_state.params), "checkpoint": str(out / "checkpoints"),
        "history": meta["history"],
    })
    if test_raw is not None:
        results["ema_decay"] = task.ema_decay
        results["test_without_ema"] = {k: test_raw[k] for k in test_raw if k != "n_images"}
    return results


def train(cfg, data, out_dir, *, resume=True, progress=True, stop_after_steps=None):
    """Train ``cfg.task`` on ``data`` into ``out_dir``; returns the results dict (see module doc).

    ``resume``: continue from ``out_dir/checkpoints/latest`` when present. ``stop_after_steps``
    (testing): return right after that step *without* saving, as a killed process would.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = LoopSettings.from_config(cfg)
    n_train = _check_splits(steps.make_task(cfg), data, settings.batch_size)
    task, step_fns = _cached_task_and_steps(cfg, n_train)
    ckpt = checkpoint.Checkpointer(out / "checkpoints", cfg)
    log = _Log(out / "metrics.jsonl")
    try:
        state, meta = _initial_state(cfg, task, ckpt, log, resume)
        state = step_fns.put_state(state)
        t_start = time.perf_counter() - float(meta["train_seconds"])
        for epoch in range(int(meta["epochs_done"]), settings.epochs):
            if meta["stopped_early"]:
                break
            state, stopped_at = _train_epoch(task, step_fns, state, data, epoch, settings, ckpt, log, meta, t_start,
                                             progress, stop_after_steps)
            if stopped_at is not None:
                return {"interrupted_at_step": stopped_at}
            _validate_epoch(task, step_fns, state, data, epoch, settings, ckpt, log, meta, t_start)
        best_state, test, val_best, test_raw = _test_best(task, step_fns, state, data, settings, ckpt)
    finally:
        log.close()
        ckpt.close()
    results = _results(task, state, best_state, meta, test, val_best, test_raw, data, out)
    (out / "results.json").write_text(json.dumps(results, indent=2, sort_keys=True, default=float))
    return results


def _param_count(params):
    from mreg.models import param_count

    return param_count(jax.device_get(params))


def init_from_trained(state, ckpt_dir):
    """``state`` with the weights (and moving averages) of a trained checkpoint of the same model.

    The optimizer, step and random key stay ``state``'s own: training starts afresh from those
    weights (fine-tuning on new data). A checkpoint of another architecture is a
    ``steps.DataMismatchError`` naming the difference.
    """
    _, trained, _ = load_trained(ckpt_dir, "best")
    for name in ("params", "batch_stats"):
        want = jax.tree_util.tree_map(lambda a: (tuple(a.shape), str(a.dtype)), getattr(state, name))
        have = jax.tree_util.tree_map(lambda a: (tuple(a.shape), str(a.dtype)), getattr(trained, name))
        if want != have:
            raise steps.DataMismatchError(f"train.init_from={ckpt_dir}: its {name} do not match this config's model "
                                       "(another architecture or input channels)")
    weights = {"params": trained.params, "batch_stats": trained.batch_stats}
    ema = None if state.ema is None else jax.tree_util.tree_map(lambda a: jnp.array(a, copy=True), weights)  # own buffers (donated)
    return state.replace(params=weights["params"], batch_stats=weights["batch_stats"], ema=ema)


def load_trained(ckpt_dir, which="best"):
    """(task, state, cfg) of a trained checkpoint folder, the model rebuilt from its saved config;
    a state trained with ``train.ema_decay`` comes with its moving-average weights in place.
    ``ckpt_dir``: a folder or a name under the models folder (``checkpoint.resolve_checkpoint``)."""
    ckpt_dir = checkpoint.resolve_checkpoint(ckpt_dir)
    cfg = checkpoint.read_config(ckpt_dir)
    task = steps.make_task(cfg)
    template = jax.eval_shape(lambda: steps.init_state(task, 0))
    state, _ = checkpoint.restore(ckpt_dir, template, which, expected_signature=checkpoint.model_cfg_signature(cfg.model))
    return task, averaged(state), cfg
