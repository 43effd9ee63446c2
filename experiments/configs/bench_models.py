"""`experiments/bench_models.py`: inference speed of the networks (one jitted forward pass)."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.repeats = 7  # timed passes per model (after 2 warm-up passes); the median is reported
    c.batch = 1  # images per pass
    return c
