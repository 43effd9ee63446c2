"""Config of experiments/error_budget.py: where the static registration error of the demo's bench comes from.

The demo's static sequence (mreg/configs/demo.py: its seed, patient femur and twin), rendered once per
``variants`` entry with that entry's overrides of the twin (``track.sim.*`` keys of the demo config).
"""

import ml_collections

from mreg.config import load_config
from mreg.configs import CONFIGS_DIR


def get_config():
    c = ml_collections.ConfigDict()
    c.demo = load_config(CONFIGS_DIR / "demo.py")  # the bench, its static protocol and the pipeline
    c.demo.static.n_poses, c.demo.static.frames_per_pose = 40, 1  # 40 camera positions, one frame each
    dev = "track.sim.camera.device."
    c.variants = ml_collections.ConfigDict(dict(  # name -> overrides of the demo config
        default=(),
        no_bias=(dev + "bias_rms_mm=(0.0, 0.0)", dev + "drift_rms_mm=(0.0, 0.0)"),
        no_extrinsic_error=(dev + "extrinsic_rot_err_deg=(0.0, 0.0)", dev + "extrinsic_trans_err_mm=(0.0, 0.0)"),
        no_subsurface=(dev + "subsurface_scale=(0.0, 0.0)",),
        no_edge_fattening=(dev + "edge_fattening_px=(0, 0)",),
        one_unit=(dev + "population=False",),  # the single 0.5 mm unit of camera.device_seed, no device effects
    ))
    c.max_points = 4096  # registered points of the whole visible femur (evenly thinned)
    c.docs_path = ""  # also write the markdown table here (e.g. docs/error_budget_table.md); "" = only DIR/table.md
    return c
