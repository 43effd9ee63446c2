"""`experiments/bench_tracking.py`: the pipeline on fresh twin sequences (seeds never used in training).

Three sequences, rendered once into ``cache_dir`` (by `mreg simulate`, keyed by their config):
static (the camera at ``static.n_poses`` positions, ``frames_per_pose`` frames each), the default
hand-held motion, and a fast hand-held motion (larger, quicker swings).
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.track = load_config(CONFIGS_DIR / "track.py")  # the pipeline as `mreg track` runs it
    c.track.sim.workers = 2
    c.cache_dir = "runs/bench_tracking_frames"
    c.static = ml_collections.ConfigDict(dict(seed=9001, n_poses=10, frames_per_pose=10))
    c.dynamic = ml_collections.ConfigDict(dict(seed=9002, duration_s=20.0))
    c.fast = ml_collections.ConfigDict(dict(seed=9003, duration_s=20.0, amplitude_deg=(25.0, 20.0, 10.0),
                                            frequency_range_hz=(0.1, 1.2), max_speed_mm_s=230.0))
    c.compare_filters = ("none", "moving_average")  # also run the two motions with these output filters
    c.init_frames = 100  # static frames registered from scratch each (init_success_rate)
    c.paper_size = True
    c.docs_path = ""  # also write the markdown report here (docs/tracking.md) and the plot beside it  # also time the per-frame segmenter at the paper's size (random weights)
    return c
