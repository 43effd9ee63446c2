"""`experiments/bench_camera.py`: timing of the D415 model (mreg/sim/d415.py, d415_noise.py, d415_invalid.py) at 1280x720 and 640x360."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.repeats = 10  # timed calls per function (after one warm-up call); the median is reported
    return c
