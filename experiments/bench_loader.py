"""Benchmark: segmenter crops per second from a dataset folder (augmented 128x128 batches).

    python experiments/bench_loader.py --config.data=DIR --out OUT   -> OUT/results.json

Batches of 64 through ``mreg.data.dataset.segmenter_batches`` (gather, int16 decode,
random crop, flips, +-90 deg rotations, scale: one jitted gather per batch), after
warm-up. Target (issue 3): >= 2,000 crops/s on the 2-core machine.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.config import ConfigError

CONFIG = Path(__file__).parent / "configs" / "bench_loader.py"


def main(cfg, out_dir):
    from mreg.data import dataset as ds

    if not cfg.data:
        raise ConfigError("set data: a mreg make-dataset folder (--config.data=DIR)")
    batch, batches = int(cfg.batch), int(cfg.batches)
    t0 = time.perf_counter()
    data = ds.load_dataset(cfg.data)
    load_s = time.perf_counter() - t0
    n = len(data["session"])
    table = ds.augmentation_table(n, max(n, data["index"]["n_samples"]), seed=0)
    ids = np.arange(len(table["capture"]))
    it = ds.segmenter_batches(data, table, ids, batch, seed=0, epoch=0)
    for _ in range(3):  # warm-up (compilation)
        next(it)["xyz"].block_until_ready()
    t0 = time.perf_counter()
    k = 0
    for b in it:
        b["xyz"].block_until_ready()
        k += 1
        if k == batches:
            break
    dt = time.perf_counter() - t0
    res = {"crops_per_s": k * batch / dt, "batch": batch, "batches": k, "load_dataset_s": load_s,
           "n_captures": n, "target_crops_per_s": 2000, "load_avg_1min": os.getloadavg()[0]}
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
