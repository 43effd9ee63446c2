"""Config of experiments/depth_correction.py: a per-device depth correction learned from tracked captures.

The twin as `mreg track` simulates it (mreg/configs/track.py ``sim``), its sessions drawing
their D415 from a pool of ``units`` units, so that sessions revisit a unit. The first unit drawn is
the corrected one: ``train_sessions`` of its sessions give the training captures (``poses`` static
camera views each), ``test_sessions`` further sessions of it and ``test_sessions`` sessions of another
unit the test captures. Each capture is registered (the ICP of ``track.icp``, from the true pose)
on the femur's visible pixels, before and after the correction.
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.seed = 7301  # the twin's seed (never a training seed)
    c.track = load_config(CONFIGS_DIR / "track.py")  # its sim block: the twin; icp: the registration
    c.track.sim.anatomy.femur = "femurs/bp3d_taro_femur_r.stl"  # one patient's femur in every session (as `mreg demo`)
    c.track.sim.camera.device.units = 2  # sessions draw their unit from a pool of 2, so units come back
    c.train_sessions = 12  # sessions of the corrected unit whose captures train the correction
    c.test_sessions = 2  # new sessions of the corrected unit, and as many of another unit
    c.poses = 10  # static camera views per session (the static protocol's distances and cone)
    c.max_sessions = 60  # sessions scanned for the units
    c.poses_from = ("truth", "tracker", "self")  # training poses: the simulator's, the tracker chain's, the registrations'

    c.self_rounds = 2  # rounds of (register the training captures, refit) for "self"
    c.extrinsics = True  # also refine the depth-to-colour extrinsics (with "truth" / "tracker" poses)
    c.rounds = 3  # rounds of (fit the bias grid, fit the extrinsics)
    c.correction = ml_collections.ConfigDict(dict(
        grid_shape=(36, 64),  # (rows, cols) of the bias grid over the depth imager's normalised image
        x_range=(-0.66, 0.66), y_range=(-0.38, 0.38),  # its extent (X/Z, Y/Z): the D415's depth field of view
        z_ref_mm=500.0,  # depth at which the grid holds the bias (it grows as (z / z_ref)^2)
        smoothness=30.0,  # weight of the second-difference penalty (per sample per grid node)
        prior=1e-2,  # pull towards zero bias (per sample per grid node): nodes without samples
    ))
    c.sample_max_abs_mm = 25.0  # a pixel whose depth is this far off the model surface is not sampled
    c.point_stride = 2  # every 2nd row and column of the femur's pixels is registered
    c.max_points = 4096  # registered points per capture (evenly thinned)
    c.docs_path = ""  # also write the markdown table here (e.g. docs/depth_correction_table.md); "" = only DIR/table.md
    return c
