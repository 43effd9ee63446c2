"""Config of experiments/paper.py: the paper's two experiments at the paper's sizes on the demo's bench.

The demo's bench (mreg/configs/demo.py: its seed, patient femur, twin and pipeline). Stage 1: the
camera at 40 positions about the fixed knee, 50 frames each. Stage 2: hand-held motions of the same
knee, one per ``motions`` entry (its ``hand_held.motion_seed``: another draw of the motion on the
same bench), each ``demo.dynamic.duration_s`` long and offered in real time.
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.demo = load_config(CONFIGS_DIR / "demo.py")  # the bench, its two protocols and the pipeline
    c.demo.static.n_poses, c.demo.static.frames_per_pose = 40, 50  # the paper's stage 1
    c.demo.dynamic.duration_s = 45.0  # each motion (the paper's three last 40-50 s), 30 Hz
    c.demo.overlay_every = 0
    c.motions = (1, 2, 3)  # hand_held.motion_seed of each motion (-1: the bench's seed, the demo's motion)
    c.docs_path = ""  # also write the markdown tables here (e.g. docs/paper_table.md); "" = only DIR/table.md
    return c
