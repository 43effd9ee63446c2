"""`experiments/bench_icp.py`: jitted JAX point-to-plane ICP against Open3D's, on the same distal-femur view."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.points = 3000  # points of the ray-cast view
    c.noise_mm = 0.5  # depth noise of the view (mm RMS, along the viewing rays)
    c.iterations = 30  # maximum ICP iterations (both libraries)
    c.voxel_mm = 1.0  # voxel of the closest-point field (mm)
    c.offset_deg = 5.0  # initial poses: rotation offset from the truth (deg, random axis through the distal centre)
    c.offset_mm = 5.0  # ... and translation offset (mm, random direction)
    c.gate_mm = 10.0  # correspondence gate (mm, both libraries)
    c.starts = 8  # distinct initial poses timed per method
    c.repeats = 5  # timed runs per initial pose (median)
    c.batch = 64  # initial poses of the vmapped batch
    c.cache_dir = ""  # closest-point field cache ("" = $MREG_CACHE_DIR or ~/.cache/mreg)
    c.cpus = (1, "all")  # CPU placements measured, each in a fresh process: CPU counts, "all" = every allowed CPU
    return c
