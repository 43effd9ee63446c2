"""Config of ``mreg register``: closest-point field grid, initialisation, ICP solver and decision settings (mm, rad).

The values are the code's defaults (GlobalConfig, ICPConfig, DecisionConfig; tested equal)."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.field = ml_collections.ConfigDict(dict(
        voxel_mm=1.0,        # voxel edge of the closest-point field
        region="distal",     # "distal" (the distal length_mm along the mechanical axis) or "full"
        length_mm=120.0,
        margin_mm=15.0,
        cache_dir="",        # "" = $MREG_CACHE_DIR or ~/.cache/mreg
    ))
    c.init_method = "global"  # without --init: global (camera-frame points, any frame) | multi_start (about the identity) | fpfh
    c.global_init = ml_collections.ConfigDict(dict(
        prior_tilt_deg=30.0,      # set-up prior: optical axis from -anterior tilted this much towards distal
        cap_deg=60.0,             # view directions within this of it ...
        n_directions=24,          # ... this many, each at n_rolls rolls over the full turn
        n_rolls=12,
        fpfh_seeds=1,             # FPFH + RANSAC hypotheses
        fpfh_voxel_mm=4.0,
        fpfh_max_iteration=20000,
        coarse_points=256,        # stage 1: every hypothesis on this many points, wide gate
        coarse_iterations=10,
        coarse_max_distance_mm=20.0,
        n_refine=8,               # stage 2: the best distinct few on more points
        refine_points=1024,
        refine_iterations=20,
        trim_mm=5.0,              # residual cap of the ranking cost
        seed=0,
    ))
    c.icp = ml_collections.ConfigDict(dict(
        max_iterations=30,
        step_tol_mm=1e-2,    # stop when the pending step is below both (ICPConfig's defaults)
        step_tol_rad=1e-4,
        max_distance_mm=10.0,
        trim_keep=1.0,
        kernel="l2",         # l2 | huber | tukey | geman_mcclure
        kernel_scale_mm=1.0,
        damping=1e-6,
        correspondence="field_nearest",  # field_nearest | field_trilinear | vertex_nn
        max_outside_fraction=0.5,
        min_fitness=0.0,
        max_condition=1e7,
        min_thickness_mm=0.3,
        metric="point_to_plane",  # the ICP's objective: point_to_plane (the paper's) | point_to_point
    ))
    c.decision = ml_collections.ConfigDict(dict(
        min_points=150,
        min_radius_mm=15.0,       # RMS distance of the points from their centroid
        min_thickness_mm=1.0,     # their smallest standard deviation
        max_rms_ratio=1.4,        # residual RMS / the noise expected at the points (with the model error)
        model_error_mm=0.3,
        min_fitness=0.95,
        max_condition=150.0,
        max_rot_std_deg=1.0,      # largest rotation standard deviation in the fit's covariance
        min_cost_margin=1.2,      # runner-up cost / best cost of the global search
        max_pred_mm=10.0,         # tracking: gates against a predicted pose
        max_pred_deg=10.0,
    ))
    return c
