"""`experiments/hip_constraint.py`: the hip-centre prior on weakly constrained registrations.

The hip centre from ``hip_poses`` tracked leg poses about the hip (pivot calibration), then
``trials`` small, noisy, tilted views of the distal femur registered with and without the prior.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.trials = 30  # weak views registered (each with and without the prior)
    c.points = 600  # points per view
    c.patch_mm = 35.0  # the views keep the surface within this of the distal end (mm)
    c.noise_mm = 1.0  # depth noise of the views (mm RMS, along the viewing rays)
    c.tilt = 0.01  # depth bias per mm of image x (mm/mm): a tilt across the image
    c.hip_poses = 20  # leg poses about the hip (up to +-25 deg) for the pivot calibration
    c.track_noise_mm = 0.5  # tracking noise of those poses: translation (mm, standard deviation per axis)
    c.track_noise_deg = 0.3  # ... and rotation (deg, standard deviation per axis)
    c.cache_dir = ""  # closest-point field cache ("" = $MREG_CACHE_DIR or ~/.cache/mreg)
    c.seed = 0  # the poses' generator and the first view's seed
    return c
