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

Localiser errors are reported in *original image* pixels: ``loc_error_px_*`` =
``data.downscale`` x the error in network-input pixels (``loc_error_input_px_*``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp
from tqdm.auto import tqdm

from mreg import metrics as M
from mreg.config import to_dict
from mreg.train import checkpoint as C
from mreg.train import steps as St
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
        s = M.summarize({k: per_image[k] for k in St.SEG_METRICS})
        return s
    err = np.asarray(per_image["loc_error_px"], np.float64)
    s = M.summarize({"loc_error_px": err * downscale, "loc_error_input_px": err})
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
        task = St.make_task(cfg, n_train)
        _STEP_CACHE[key] = (task,) + _step_fns(task, cfg)
    return _STEP_CACHE[key]


def _step_fns(task, cfg):
    """(train_step, eval_step, put_batch, put_state) — single device or data-parallel."""
    if St.cfg_get(cfg, "train.data_parallel", False):
        from mreg.train import parallel as P

        mesh = P.make_mesh()
        ts, es = P.make_sharded_steps(task, mesh)
        return ts, es, lambda b: P.shard_batch(b, mesh), lambda s: P.replicate(s, mesh)
    ident = lambda x: x
    return St.make_train_step(task), St.make_eval_step(task), ident, ident


def train(cfg, data, out_dir, *, resume=True, progress=True, stop_after_steps=None):
    """Train ``cfg.task`` on ``data`` into ``out_dir``; returns the results dict (see module doc).

    ``resume``: continue from ``out_dir/checkpoints/latest`` when present. ``stop_after_steps``
    (testing): return right after that step *without* saving, as a killed process would.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("train", "val", "test"):
        if name not in data:
            raise St.DataMismatchError(f"data has no {name!r} split (has {sorted(data)})")
    task0 = St.make_task(cfg)
    n_train = St.check_arrays(task0, data["train"], "train split")
    St.check_arrays(task0, data["val"], "val split")
    St.check_arrays(task0, data["test"], "test split")
    task, train_fn, eval_fn, put, put_state = _cached_task_and_steps(cfg, n_train)
    bs = int(St.cfg_get(cfg, "train.batch_size", 16))
    if n_train < bs:
        raise St.DataMismatchError(f"train split has {n_train} samples, fewer than batch_size {bs}")
    ebs = int(St.cfg_get(cfg, "train.eval_batch_size", bs))
    epochs = int(St.cfg_get(cfg, "train.epochs", 1))
    patience = int(St.cfg_get(cfg, "train.patience", 0) or 0)
    data_seed = int(St.cfg_get(cfg, "train.data_seed", 0))
    ckpt_every = int(St.cfg_get(cfg, "train.ckpt_every_steps", 0) or 0)
    log_every = max(int(St.cfg_get(cfg, "train.log_every_steps", 10) or 10), 1)
    downscale = float(St.cfg_get(cfg, "data.downscale", 1.0) or 1.0)
    spe = task.steps_per_epoch

    ckpt = C.Checkpointer(out / "checkpoints", cfg)
    log = _Log(out / "metrics.jsonl")
    state = St.init_state(task, int(St.cfg_get(cfg, "seed", 0)))
    meta = {"epochs_done": 0, "history": [], "best": None, "best_epoch": None, "bad_epochs": 0,
            "stopped_early": False, "train_seconds": 0.0}
    if resume and ckpt.latest_step() is not None:
        state, meta = ckpt.restore(state)
        log(event="resume", step=int(state.step))
    elif St.cfg_get(cfg, "train.init_from", ""):
        state = init_from_trained(state, str(cfg.train.init_from))
        log(event="init_from", checkpoint=str(cfg.train.init_from))
    state = put_state(state)
    keys = task.input_keys
    t_start = time.perf_counter() - float(meta["train_seconds"])
    try:
        for epoch in range(int(meta["epochs_done"]), epochs):
            if meta["stopped_early"]:
                break
            step = int(state.step)
            start_batch = step - epoch * spe
            bar = tqdm(total=spe, initial=start_batch, desc=f"{task.kind} epoch {epoch + 1}/{epochs}",
                       disable=not progress, leave=False)
            for batch, _ in batches_from_arrays(data["train"], bs, data_seed, epoch, True, True,
                                                start_batch, keys):
                state, m = train_fn(state, put(batch))
                step += 1  # counted here: int(state.step) would wait for the step to finish
                bar.update(1)
                if step % log_every == 0 or step == 1:
                    mm = {k: float(v) for k, v in m.items()}
                    bar.set_postfix(loss=f"{mm['loss']:.4g}")
                    log(event="train", step=step, epoch=epoch, **mm)
                if stop_after_steps is not None and step >= stop_after_steps:
                    bar.close()
                    return {"interrupted_at_step": step}
                if ckpt_every and step % ckpt_every == 0:
                    meta["train_seconds"] = time.perf_counter() - t_start
                    ckpt.save_latest(state, meta)
            bar.close()
            val = summarize_task(task, evaluate_arrays(task, eval_fn, averaged(state), data["val"], ebs, put),
                                 downscale)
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
            if patience and meta["bad_epochs"] >= patience:
                meta["stopped_early"] = True
            meta["train_seconds"] = time.perf_counter() - t_start
            log(event="val", epoch=epoch + 1, step=int(state.step), improved=improved, **val)
            if improved:
                ckpt.save_best(state, meta)
            ckpt.save_latest(state, meta)
        best_state, best_meta = ckpt.restore(state, which="best")
        best_state = put_state(best_state)
        run = lambda st, split: summarize_task(task, evaluate_arrays(task, eval_fn, st, data[split], ebs, put),
                                               downscale)
        test, val_best = run(averaged(best_state), "test"), run(averaged(best_state), "val")
        # the same step's raw weights, for what the average gave
        test_raw = run(best_state, "test") if best_state.ema is not None else None
    finally:
        log.close()
        ckpt.close()
    results = dict(test)
    results.update({
        "task": task.kind, "monitor": task.monitor, "best_val": meta["best"], "best_epoch": meta["best_epoch"],
        "epochs_run": meta["epochs_done"], "stopped_early": meta["stopped_early"], "steps": int(state.step),
        "best_step": int(best_state.step), "train_seconds": round(float(meta["train_seconds"]), 2),
        "n_train": n_train, "n_val": len(data["val"][keys[0]]), "n_test": len(data["test"][keys[0]]),
        "val": {k: val_best[k] for k in val_best if not k.endswith("_sd")},
        "param_count": _param_count(best_state.params), "checkpoint": str(out / "checkpoints"),
        "history": meta["history"],
    })
    if test_raw is not None:
        results["ema_decay"] = task.ema_decay
        results["test_without_ema"] = {k: test_raw[k] for k in test_raw if k != "n_images"}
    (out / "results.json").write_text(json.dumps(results, indent=2, sort_keys=True, default=float))
    return results


def _param_count(params):
    from mreg.models import param_count

    return param_count(jax.device_get(params))


def init_from_trained(state, ckpt_dir):
    """``state`` with the weights (and moving averages) of a trained checkpoint of the same model.

    The optimizer, step and random key stay ``state``'s own: training starts afresh from those
    weights (fine-tuning on new data). A checkpoint of another architecture is a
    ``St.DataMismatchError`` naming the difference.
    """
    _, trained, _ = load_trained(ckpt_dir, "best")
    for name in ("params", "batch_stats"):
        want = jax.tree_util.tree_map(lambda a: (tuple(a.shape), str(a.dtype)), getattr(state, name))
        have = jax.tree_util.tree_map(lambda a: (tuple(a.shape), str(a.dtype)), getattr(trained, name))
        if want != have:
            raise St.DataMismatchError(f"train.init_from={ckpt_dir}: its {name} do not match this config's model "
                                       "(another architecture or input channels)")
    weights = {"params": trained.params, "batch_stats": trained.batch_stats}
    ema = None if state.ema is None else jax.tree_util.tree_map(lambda a: jnp.array(a, copy=True), weights)  # own buffers (donated)
    return state.replace(params=weights["params"], batch_stats=weights["batch_stats"], ema=ema)


def load_trained(ckpt_dir, which="best"):
    """(task, state, cfg) of a trained checkpoint folder, the model rebuilt from its saved config;
    a state trained with ``train.ema_decay`` comes with its moving-average weights in place.
    ``ckpt_dir``: a folder or a name under the models folder (``C.resolve_checkpoint``)."""
    ckpt_dir = C.resolve_checkpoint(ckpt_dir)
    cfg = C.read_config(ckpt_dir)
    task = St.make_task(cfg)
    template = jax.eval_shape(lambda: St.init_state(task, 0))
    state, _ = C.restore(ckpt_dir, template, which, expected_signature=C.model_cfg_signature(cfg.model))
    return task, averaged(state), cfg
