"""Config of experiments/ablations.py: the pipeline's choices and the twin's hardships, one change at a time.

Every variant is a list of overrides of the demo config (mreg/configs/demo.py: its bench, patient femur,
twin and pipeline); a pipeline variant is tracked on the default's rendered frames, a twin variant
renders its own. ``sequences`` names what a variant runs: static, dynamic or both.
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.demo = load_config(CONFIGS_DIR / "demo.py")  # the bench, its two protocols and the pipeline
    c.demo.static.n_poses, c.demo.static.frames_per_pose = 40, 5  # 40 camera positions, 5 frames each
    c.demo.dynamic.duration_s = 30.0  # the hand-held motion (30 Hz, offered in real time)
    c.demo.overlay_every = 0
    dev, scene = "track.sim.camera.device.", "track.sim.scene."
    both, static, dynamic = ("static", "dynamic"), ("static",), ("dynamic",)
    c.variants = ml_collections.ConfigDict(dict(  # name -> (overrides of the demo config, sequences run)
        default=((), both),
        # the pipeline, on the default's frames
        uniform_weights=(("track.tracking.weighting=uniform",), both),  # a binary mask, not the probabilities
        point_to_point=(("track.icp.metric=point_to_point", "track.icp.max_iterations=100"), both),  # both ICPs; 100 steps: it converges in ~40
        filter_none=(("track.tracking.filter=none",), dynamic),  # the registration as delivered
        filter_moving_average=(("track.tracking.filter=moving_average",), dynamic),  # the paper's, 5 frames
        camera_10hz=(("track.sim.hand_held.fps=10.0",), dynamic),  # the update rate the camera allows
        # the twin
        low_distortion=((dev + "bias_rms_mm=(0.5, 0.5)", dev + "drift_rms_mm=(0.0, 0.0)"), static),
        high_distortion=((dev + "bias_rms_mm=(2.0, 3.0)",), static),
        small_incision=((scene + "expose_patella=False", scene + "incision_distal_mm=(0.0, 0.0)"), static),
    ))
    c.distance_bins_mm = (400.0, 550.0, 700.0, 850.0, 1000.0)  # the default's static errors by camera distance
    c.docs_path = ""  # also write the markdown table here (e.g. docs/ablations_table.md); "" = only DIR/table.md
    return c
