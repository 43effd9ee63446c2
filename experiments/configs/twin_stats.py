"""`experiments/twin_stats.py`: the digital twin's measurable statistics over fresh dataset sessions.

The twin exactly as `mreg make-dataset` draws it (mreg/configs/dataset.py: one bench per
session, its camera views), on seeds never used for training; ``poses_per_session`` views each.
Targets: data_specs/twin.md.
"""

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = load_config(CONFIGS_DIR / "dataset.py")
    c.seed = 7100  # fresh sessions (the shipped data sets use seeds 0-3)
    c.n_sessions = 24
    c.poses_per_session = 2
    c.crop_px = 128  # femur share of this square window about the femur's image centre (the paper's test crop)
    c.bias_depth_mm = 500.0  # depth at which each device's bias RMS is reported
    c.docs_path = ""  # also write the markdown table here (docs/twin.md)
    return c
