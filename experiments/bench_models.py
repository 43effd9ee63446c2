"""Inference speed of the networks: one jitted forward pass, median ms after warm-up.

    python experiments/bench_models.py --out DIR [--repeats N] [--batch B]

Times one 128x128 U-Net pass and one 355x627 localiser pass (batch 1 by default, eval mode) for
the default (CPU) and the paper-size widths (4-channel U-Net input, the paper's), and the shipped
models as configured in mreg/shipped_models/*/config.json ("shipped": the 7-channel U-Net of width 12, the
localiser at its half-resolution input), and writes DIR/results.json with ``unet_ms`` and
``localiser_ms`` = {width_name: median ms}, the parameter counts, input shapes and the device.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp

from mreg import models as Mo
from mreg.train.checkpoint import SHIPPED_MODELS_DIR

WIDTHS = {
    "unet": {"default": Mo.DEFAULT_UNET, "paper": Mo.PAPER_UNET},
    "localiser": {"default": {"widths": Mo.DEFAULT_WIDTHS}, "paper": {"widths": Mo.PAPER_WIDTHS}},
}
INPUT_HW = {"unet": (128, 128), "localiser": Mo.LOCALISER_INPUT_HW}
CHANNELS = {"unet": 4, "localiser": 3}


def variants(arch, batch):
    """{name: (module, input shape)}: the default and paper widths, and the shipped model."""
    out = {}
    for name, kw in WIDTHS[arch].items():
        out[name] = (Mo.build_model(dict(kw, architecture=arch)),
                     (batch,) + tuple(INPUT_HW[arch]) + (CHANNELS[arch],))
    shipped = SHIPPED_MODELS_DIR / ("segmenter" if arch == "unet" else "localiser") / "config.json"
    if shipped.is_file():
        cfg = json.loads(shipped.read_text())
        model = Mo.build_model(cfg["model"])
        if arch == "unet":
            hw, c = (int(cfg["augment"]["crop_size"]),) * 2, int(cfg["model"].get("in_channels", 4))
        else:
            hw, c = tuple(cfg["data"]["input_hw"]), 3
        out["shipped"] = (model, (batch,) + tuple(hw) + (c,))
    return out


def time_pass(model, shape, repeats, warmup=2):
    """(median ms, parameter count) of a jitted eval-mode forward pass on random input."""
    variables = Mo.init_variables(model, 0, (1,) + shape[1:])
    fwd = jax.jit(lambda v, x: model.apply(v, x, train=False))
    x = jnp.asarray(np.random.default_rng(0).normal(size=shape), jnp.float32)
    for _ in range(warmup):
        jax.block_until_ready(fwd(variables, x))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(variables, x))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), Mo.param_count(variables["params"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory (results.json)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--batch", type=int, default=1)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"batch": args.batch, "repeats": args.repeats, "device": str(jax.devices()[0]),
               "platform": platform.processor() or platform.machine(), "params": {}}
    results["input_shape"] = {}
    for arch in ("unet", "localiser"):
        results[f"{arch}_ms"] = {}
        results["params"][arch] = {}
        results["input_shape"][arch] = {}
        for name, (model, shape) in variants(arch, args.batch).items():
            ms, n = time_pass(model, shape, args.repeats)
            results[f"{arch}_ms"][name] = round(ms, 3)
            results["params"][arch][name] = n
            results["input_shape"][arch][name] = list(shape)
            print(f"{arch:9s} {name:7s} {n:>10,d} params  {ms:8.2f} ms/pass  input {shape}", flush=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
