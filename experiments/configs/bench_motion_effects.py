"""`experiments/bench_motion_effects.py`: the hand-held protocol's motion effects and their cost.

Session 0 of mreg/configs/simulate.py with ``protocol = "hand_held"``.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.frames = 10  # hand-held frames timed (evenly spread, 30 frames from either end) and measured for smear
    c.track_s = 0.0  # > 0: also track a hand-held sequence this long (s) rendered before / now; 0: skip
    return c
