"""`experiments/device_registration.py`: perfect-mask registration error on the D415 population and on one unit.

Frames: ``frames`` static-protocol views per session of ``sim`` (mreg/configs/simulate.py,
one frame per pose, 200 probe points), sessions 0 .. ``sessions`` - 1, captured twice: with
``population_device`` as ``sim.camera.device`` (the drawn units) and with
``sim.camera.device.population`` False (today's single unit).
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.sessions = 6  # capture sessions (benches)
    c.frames = 2  # static-protocol camera poses per session, one frame each (sets sim.static.n_poses)
    c.verbose = False  # print one line per registered frame (population, session, frame, points, status, mm, deg)
    c.sim = load_config(CONFIGS_DIR / "simulate.py")  # the twin of both runs
    c.sim.static.frames_per_pose = 1
    c.sim.tracker.probe_points = 200
    c.population_device = c.sim.camera.device.copy_and_resolve_references()  # camera.device of the population run
    c.population_device.population = True
    return c
