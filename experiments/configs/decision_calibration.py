"""Config of experiments/decision_calibration.py: which good and bad registrations to simulate.

Twin frames (the twin as mreg/configs/simulate.py sets it up): ``sessions`` benches (one knee flexion and wound exposure each, from ``flexions_deg`` and ``exposures``), each with
``static_poses`` camera poses of the static protocol and every ``hand_held_stride``-th frame of
``hand_held_s`` seconds of the hand-held protocol. Synthetic views: ``synthetic_views`` ray-cast
views (``registration.synthetic``) per model file, the model in ``file_frames`` random rigid
frames. ``global_init`` / ``decision``: GlobalConfig (its own fields) / DecisionConfig, their code
defaults unless overridden.
"""

import ml_collections

from mreg.registration.decision import DecisionConfig
from mreg.registration.global_init import GlobalConfig


def get_config():
    c = ml_collections.ConfigDict()
    c.anatomy = ml_collections.ConfigDict()
    c.anatomy.dir = ""                # "" -> $MREG_ANATOMY_DIR or ../shared/data/anatomy (also the twin's)
    c.sessions = 4
    c.flexions_deg = (30.0, 55.0, 75.0, 90.0)  # session i: flexions_deg[i % len], exposures[i % len]
    c.exposures = (0.7,)              # scene.exposure: 0 small window .. 1 maximum
    c.static_poses = 40
    c.static_distance_mm = (300.0, 700.0)
    c.static_cone_deg = 35.0
    c.hand_held_s = 20.0
    c.hand_held_stride = 60           # every 60th frame at 30 fps: one frame per 2 s
    c.model = "FemurR.stl"            # in the anatomy folder: the twin's femur (its only population entry; each
    #                                   session deforms it, and its twin frames are registered to that session's femur)
    c.wrong_model = "femurs/bp3d_taro_femur_r.stl"  # another person's femur: every registration to it is wrong
    c.wrong_model_every = 4           # register every 4th twin frame to it
    c.synthetic_models = ("FemurR.stl", "femurs/bp3d_taro_femur_r.stl")
    c.synthetic_views = 25
    c.file_frames = 2                 # the model in its file frame and in random rigid frames
    c.perturb_deg = (6.0, 20.0)       # perturbed true poses, judged without refinement
    c.perturb_mm = (0.0, 10.0)
    c.blobs = 15                      # compact / flat / spherical point sets registered from scratch
    c.success_mm = 5.0                # a pose within both is good
    c.success_deg = 5.0
    c.field_cache_dir = ""            # "" = $MREG_CACHE_DIR or ~/.cache/mreg
    c.seed = 0
    c.rows_path = ""                  # rows.json of an earlier run: judge those rows again, simulate nothing ("" = simulate)
    c.global_init = ml_collections.ConfigDict(
        {k: v for k, v in GlobalConfig()._asdict().items() if k not in ("icp", "decision")})
    c.decision = ml_collections.ConfigDict(DecisionConfig()._asdict())
    return c
