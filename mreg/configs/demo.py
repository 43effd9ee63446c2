"""`mreg demo`: the paper's two experiments, shortened, end to end on the twin with the shipped models.

Static (stage 1): the camera at ``static.n_poses`` positions about a fixed knee,
``static.frames_per_pose`` frames each. Dynamic (stage 2): ``dynamic.duration_s`` of the hand-held
knee motion at 30 Hz, offered in real time. Both sequences come from one bench (``seed``: one knee,
femur, D415 unit and scene) and are tracked by `mreg track`'s pipeline.
"""

from pathlib import Path

import ml_collections

from mreg.config import load_config


def get_config():
    c = ml_collections.ConfigDict()
    c.seed = 9201  # the bench: never a training seed
    c.track = load_config(Path(__file__).with_name("track.py"))  # the pipeline as `mreg track` runs it
    c.track.sim.workers = 2  # render processes
    c.track.sim.anatomy.femur = "femurs/bp3d_taro_femur_r.stl"  # the patient: a real femur the shipped networks never saw
    c.static = ml_collections.ConfigDict(dict(n_poses=8, frames_per_pose=5))
    c.dynamic = ml_collections.ConfigDict(dict(duration_s=12.0))
    c.cache_dir = "runs/cache/demo_frames"  # rendered sequences, keyed by their config ("" = render into the run)
    c.overlay_every = 90  # overlay PNG of every n-th dynamic frame (the report shows the first)
    return c
