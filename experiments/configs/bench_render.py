"""`experiments/bench_render.py`: timing of the scene renderer and the RGB shader (1280x720 and 640x360)."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.repeats = 7  # timed calls per measurement (after one warm-up call); the median and best are reported
    return c
