"""`experiments/labelling_quality.py`: the automatic labels against the simulator's ground truth.

The dataset config (mreg/configs/dataset.py: its twin and its ``labelling`` block, the
labeller's settings) with its own seed, ``n_sessions`` sessions of ``poses_per_session``
static-protocol views each, and which parts of the study to run.
"""

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = load_config(CONFIGS_DIR / "dataset.py")
    c.seed = 1000  # the sessions', views' and frames' seed (the shipped data sets use seeds 0-3)
    c.n_sessions = 10  # sessions (benches)
    c.poses_per_session = 20  # camera views per session (one still burst each)
    c.sweep = True  # label every frame at each hand-eye calibration error level, with and without ICP
    c.ceilings = True  # the ceilings: the test against the true model, and both labellers on noise-free depth
    return c
