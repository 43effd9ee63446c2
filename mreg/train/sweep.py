"""Vmapped hyperparameter sweeps: K configurations trained at once in one jitted step.

The K members share the model, loss kind, schedule shape and the data order (``train.data_seed``);
they differ in the values that live in the TrainState: the learning rate and weight decay
(``optax.inject_hyperparams`` values in the optimizer state), the loss weights
(``state.hparams``) and the seed (initial weights, dropout and augmentation rng). The step is
``jit(vmap(train_step, in_axes=(0, None)))``: states stacked on a leading K axis, one batch
broadcast to all, so member k follows exactly the trajectory of that configuration trained
alone (to float tolerance: vmapped convolutions may sum in another order).

Sweep config (``cfg.sweep``): lists ``lr``, ``weight_decay``, ``seed``, ``bce_weight``,
``dice_weight`` (segmenter), ``js_weight`` (localiser with ``loss.kind='distance_js'`` only); the
members are their Cartesian product (an empty list keeps the base value).
``sweep(cfg, data, out_dir)`` writes ``sweep.csv``, ``sweep.md`` (a table: hyperparameters,
best validation metric and its epoch, test metrics of each member's best epoch),
``sweep_curves.png`` (validation metric against epoch, one line per member) and
``metrics.jsonl``.
"""

from __future__ import annotations

import csv
import itertools
import json
import time
from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp
from tqdm.auto import tqdm

from mreg.train import loop
from mreg.train import steps

SWEEP_FIELDS = ("lr", "weight_decay", "seed", "bce_weight", "dice_weight", "js_weight")
LOSS_WEIGHTS = ("bce_weight", "dice_weight", "js_weight")  # the members' state.hparams


def swept_loss_weights(cfg):
    """The loss weights a member of this config's task and loss has: the segmenter's BCE and
    Dice weights, the localiser's JS weight (``loss.kind='distance_js'`` only)."""
    if cfg.task == "segmenter":
        return ("bce_weight", "dice_weight")
    return ("js_weight",) if cfg.loss.kind == "distance_js" else ()


def members_from_config(cfg):
    """List of member dicts {lr, weight_decay, seed, <loss weights>} (Cartesian product of ``cfg.sweep``)."""
    weights = swept_loss_weights(cfg)
    for f in LOSS_WEIGHTS:
        if f not in weights and cfg.sweep[f]:
            raise steps.TrainConfigError(f"sweep.{f} does not apply to this {cfg.task}'s loss {cfg.loss.kind!r} "
                                      f"(its loss weights: {list(weights)})")
    base = {"lr": float(cfg.optim.lr), "weight_decay": float(cfg.optim.weight_decay), "seed": int(cfg.seed)}
    base.update({f: float(cfg.loss[f]) for f in weights})
    fields = [f for f in SWEEP_FIELDS if f in base]
    axes = []
    for f in fields:
        vals = cfg.sweep[f]
        vals = list(vals) if vals else [base[f]]
        axes.append([int(v) if f == "seed" else float(v) for v in vals])
    members = [dict(zip(fields, combo)) for combo in itertools.product(*axes)]
    if not members:
        raise steps.TrainConfigError("sweep has no members")
    return members


def member_config(cfg, member):
    """The single-run config equivalent to one sweep member."""
    c = cfg.copy_and_resolve_references() if hasattr(cfg, "copy_and_resolve_references") else cfg
    with c.unlocked():
        c.optim.lr = float(member["lr"])
        c.optim.weight_decay = float(member["weight_decay"])
        c.seed = int(member["seed"])
        for f in LOSS_WEIGHTS:
            if f in member:
                c.loss[f] = float(member[f])
        del c["sweep"]
    return c


def init_members(task, members):
    """Stacked TrainState (leading axis K) of the members, built by one vmapped init."""
    col = lambda f, dt: jnp.asarray([m[f] for m in members], dt)
    hp = {k: col(k, jnp.float32) for k in LOSS_WEIGHTS if k in task.hparams}
    fn = lambda seed, lr, wd, h: steps.init_state(task, seed, lr, wd, h)
    return jax.jit(jax.vmap(fn))(col("seed", jnp.int32), col("lr", jnp.float32),
                                 col("weight_decay", jnp.float32), hp)


def make_sweep_steps(task):
    """(train_step, eval_step) over stacked states; the batch is shared by all members."""
    ts = jax.jit(jax.vmap(lambda s, b: steps.train_step(task, s, b), in_axes=(0, None)), donate_argnums=(0,))
    es = jax.jit(jax.vmap(lambda s, b: steps.eval_step(task, s, b)[0], in_axes=(0, None)))
    return ts, es


def member(states, k):
    """Member k of a stacked state."""
    return jax.tree_util.tree_map(lambda x: x[k], states)


def _eval_members(task, es, states, arrays, bs, downscale):
    """Per-member summaries (list of K dicts) of a split; es returns (K, B) arrays."""
    per = {}
    for batch, n_real in loop.batches_from_arrays(arrays, bs, shuffle=False, drop_remainder=False,
                                               keys=task.input_keys):
        for n, v in es(states, batch).items():
            per.setdefault(n, []).append(np.asarray(v)[:, :n_real])
    per = {n: np.concatenate(v, axis=1) for n, v in per.items()}
    K = next(iter(per.values())).shape[0]
    return [loop.summarize_task(task, {n: v[k] for n, v in per.items()}, downscale) for k in range(K)]


def sweep(cfg, data, out_dir, progress=True):
    """Train every member of ``cfg.sweep`` at once; returns {'members': rows, 'best_member', ...}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    members = members_from_config(cfg)
    task0 = steps.make_task(cfg)
    n_train = steps.check_arrays(task0, data["train"], "train split")
    steps.check_arrays(task0, data["val"], "val split")
    steps.check_arrays(task0, data["test"], "test split")
    task = steps.make_task(cfg, n_train)
    settings = loop.LoopSettings.from_config(cfg)
    bs, ebs, epochs = settings.batch_size, settings.eval_batch_size, settings.epochs
    data_seed, downscale = settings.data_seed, settings.downscale
    K = len(members)
    ts, es = make_sweep_steps(task)
    states = init_members(task, members)
    best = jax.tree_util.tree_map(jnp.copy, states)  # the step donates states
    best_val = np.full(K, np.nan)
    best_epoch = np.zeros(K, int)
    curves = np.zeros((K, epochs))
    sign = 1.0 if task.monitor_mode == "max" else -1.0
    keys = task.input_keys
    t0 = time.perf_counter()
    with open(out / "metrics.jsonl", "w") as log:
        for epoch in range(epochs):
            for batch, _ in tqdm(loop.batches_from_arrays(data["train"], bs, data_seed, epoch, keys=keys),
                                 total=task.steps_per_epoch, disable=not progress, leave=False,
                                 desc=f"sweep K={K} epoch {epoch + 1}/{epochs}"):
                states, m = ts(states, batch)
            loss = np.asarray(m["loss"])
            vals = _eval_members(task, es, states, data["val"], ebs, downscale)
            v = np.array([loop.monitor_value(task, s) for s in vals])
            curves[:, epoch] = v
            improved = np.isnan(best_val) | (sign * v > sign * best_val)
            best_val = np.where(improved, v, best_val)
            best_epoch = np.where(improved, epoch + 1, best_epoch)
            mask = jnp.asarray(improved)
            best = jax.tree_util.tree_map(
                lambda b, s: jnp.where(mask.reshape((K,) + (1,) * (s.ndim - 1)), s, b), best, states)
            log.write(json.dumps({"event": "val", "epoch": epoch + 1, "train_loss": loss.tolist(),
                                  task.monitor: v.tolist()}) + "\n")
    seconds = time.perf_counter() - t0
    tests = _eval_members(task, es, best, data["test"], ebs, downscale)
    rows = []
    for k, mem in enumerate(members):
        row = dict(mem)
        row.update({"member": k, f"best_val_{task.monitor}": float(best_val[k]), "best_epoch": int(best_epoch[k])})
        row.update({f"test_{n}": float(x) for n, x in tests[k].items() if not n.endswith("_sd") and n != "n_images"})
        rows.append(row)
    pick = int(np.argmax(sign * best_val))
    write_table(rows, out / "sweep.csv", out / "sweep.md")
    plot_curves(curves, members, task.monitor, out / "sweep_curves.png")
    return {"n_members": K, "members": rows, "best_member": pick, "best": rows[pick], "monitor": task.monitor,
            "epochs": epochs, "train_seconds": round(seconds, 2), "curves": curves.tolist(),
            "table": str(out / "sweep.md"), "plot": str(out / "sweep_curves.png")}


def write_table(rows, csv_path, md_path):
    """Write the member rows as CSV and as a markdown table."""
    cols = list(rows[0])
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    Path(md_path).write_text("\n".join(lines) + "\n")


def plot_curves(curves, members, metric, path):
    """PNG of validation ``metric`` against epoch, one line per member."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    epochs = np.arange(1, curves.shape[1] + 1)
    varying = [f for f in SWEEP_FIELDS if f in members[0] and len({m[f] for m in members}) > 1] or ["lr"]
    for k, m in enumerate(members):
        ax.plot(epochs, curves[k], marker="o", ms=3, label=" ".join(f"{f}={m[f]:.2g}" for f in varying))
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"validation {metric}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
