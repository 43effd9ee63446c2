"""`experiments/bench_loader.py`: segmenter crops per second from a dataset folder."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.data = ""  # a `mreg make-dataset` folder (required)
    c.batch = 64  # crops per batch
    c.batches = 60  # timed batches (after 3 warm-up batches)
    return c
