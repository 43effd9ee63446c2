"""`experiments/bench_device.py`: the D415 device population on the twin, across sessions.

Frames: ``frames`` static-protocol views per session of ``sim`` (mreg/configs/simulate.py,
one frame per pose, 200 probe points), sessions 0 .. ``sessions`` - 1.
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.sessions = 6  # capture sessions (benches), each its own drawn D415 unit
    c.frames = 3  # static-protocol camera poses per session, one frame each (sets sim.static.n_poses)
    c.off = False  # True: today's single unit in every session (sim.camera.device.population = False)
    c.sim = load_config(CONFIGS_DIR / "simulate.py")  # the twin: simulate config of the benches and frames
    c.sim.static.frames_per_pose = 1
    c.sim.tracker.probe_points = 200
    return c
