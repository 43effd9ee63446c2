"""Inference speed of the networks: one jitted forward pass, median ms after warm-up.

    python experiments/bench_models.py --out DIR [--config.repeats=N] [--config.batch=B]

Times one 128x128 U-Net pass and one 355x627 localiser pass (batch 1 by default, eval mode) for
the CPU-sized widths (``default``: ``mreg.models.CPU_UNET``, ``CPU_WIDTHS``) and the paper-size
ones (4-channel U-Net input, the paper's), and the shipped models as configured in models/*/config.json ("shipped": the 7-channel U-Net of width 12, the
localiser at its half-resolution input), and writes DIR/results.json with ``unet_ms`` and
``localiser_ms`` = {width_name: median ms}, the parameter counts, input shapes and the device.
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp

from mreg import models
from mreg.cli import script_main
from mreg.train.checkpoint import SHIPPED_MODELS_DIR

CHANNELS = {"unet": 4, "localiser": 3}  # the U-Net on the paper's depth-only input
UNET_FIELDS = dict(in_channels=CHANNELS["unet"], use_batchnorm=True, dropout=0.0)
LOCALISER_FIELDS = dict(dropout=0.0, pool_after=(0, 1))
WIDTHS = {
    "unet": {"default": dict(models.CPU_UNET, **UNET_FIELDS), "paper": dict(models.PAPER_UNET, **UNET_FIELDS)},
    "localiser": {"default": dict(widths=models.CPU_WIDTHS, **LOCALISER_FIELDS),
                  "paper": dict(widths=models.PAPER_WIDTHS, **LOCALISER_FIELDS)},
}
INPUT_HW = {"unet": (128, 128), "localiser": models.LOCALISER_INPUT_HW}
CONFIG = Path(__file__).parent / "configs" / "bench_models.py"


def variants(arch, batch):
    """{name: (module, input shape)}: the default and paper widths, and the shipped model."""
    out = {}
    for name, kw in WIDTHS[arch].items():
        out[name] = (models.build_model(dict(kw, architecture=arch)),
                     (batch,) + tuple(INPUT_HW[arch]) + (CHANNELS[arch],))
    shipped = SHIPPED_MODELS_DIR / ("segmenter" if arch == "unet" else "localiser") / "config.json"
    if shipped.is_file():
        cfg = json.loads(shipped.read_text())
        model = models.build_model(cfg["model"])
        if arch == "unet":
            hw, c = (int(cfg["augment"]["crop_size"]),) * 2, int(cfg["model"]["in_channels"])
        else:
            hw, c = tuple(cfg["data"]["input_hw"]), 3
        out["shipped"] = (model, (batch,) + tuple(hw) + (c,))
    return out


def time_pass(model, shape, repeats, warmup=2):
    """(median ms, parameter count) of a jitted eval-mode forward pass on random input."""
    variables = models.init_variables(model, 0, (1,) + shape[1:])
    fwd = jax.jit(lambda v, x: model.apply(v, x, train=False))
    x = jnp.asarray(np.random.default_rng(0).normal(size=shape), jnp.float32)
    for _ in range(warmup):
        jax.block_until_ready(fwd(variables, x))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(variables, x))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), models.param_count(variables["params"])


def main(cfg, out_dir):
    batch, repeats = int(cfg.batch), int(cfg.repeats)
    results = {"batch": batch, "repeats": repeats, "device": str(jax.devices()[0]),
               "platform": platform.processor() or platform.machine(), "params": {}}
    results["input_shape"] = {}
    for arch in ("unet", "localiser"):
        results[f"{arch}_ms"] = {}
        results["params"][arch] = {}
        results["input_shape"][arch] = {}
        for name, (model, shape) in variants(arch, batch).items():
            ms, n = time_pass(model, shape, repeats)
            results[f"{arch}_ms"][name] = round(ms, 3)
            results["params"][arch][name] = n
            results["input_shape"][arch][name] = list(shape)
            print(f"{arch:9s} {name:7s} {n:>10,d} params  {ms:8.2f} ms/pass  input {shape}", flush=True)
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
