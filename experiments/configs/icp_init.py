"""`experiments/icp_init.py`: multi-start ICP against a single ICP run (and FPFH + RANSAC) from random initial poses.

Views: noisy ray-cast views of the distal femur (``registration.synthetic.partial_view``, seed
``seed + trial``); success: final error below 2 mm (at the distal centre) and 2 deg.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.trials = 30  # random initial poses (one view each)
    c.points = 2000  # points per view
    c.noise_mm = 0.5  # depth noise of the views (mm RMS, along the viewing rays)
    c.max_deg = 45.0  # initial rotation offset: uniform in [0, max_deg] (deg) about a random axis through the distal centre
    c.max_mm = 30.0  # initial translation offset: uniform in [0, max_mm] (mm) in a random direction
    c.fpfh_trials = 5  # FPFH + RANSAC runs (it ignores the initial pose)
    c.cache_dir = ""  # closest-point field cache ("" = $MREG_CACHE_DIR or ~/.cache/mreg)
    c.seed = 0  # initial poses' generator and the first view's seed
    return c
