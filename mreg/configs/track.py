"""`mreg track`: the online pipeline (localise -> crop -> segment -> register -> filter) on a frame source.

Sources: "sim" (the digital twin, the ``sim`` block: mreg/configs/simulate.py's protocol),
"realsense[:SERIAL]" (a live D400), a .bag/.db3 recording, or a folder of frame records.
"""

from pathlib import Path

import ml_collections

from mreg.config import load_config
from mreg.registration.decision import DecisionConfig
from mreg.registration.global_init import GlobalConfig
from mreg.registration.icp import ICPConfig


def get_config():
    c = ml_collections.ConfigDict()
    c.source = "sim"
    c.pace = "real_time"  # "real_time": frames offered at their timestamps' rate, the newest wins (a camera's
    #                       queue of one); "fast": every frame, as fast as processing allows
    c.max_frames = 0  # 0 = the whole source
    c.sim = load_config(Path(__file__).with_name("simulate.py"))  # the twin's set-up and protocol
    c.sim.previews = False
    c.sim.workers = 1  # render processes ahead of the pipeline (1 = on the reader thread)

    c.anatomy = ml_collections.ConfigDict()
    c.anatomy.femur = ""  # the pre-operative femur model (STL/PLY/OBJ, m or mm, any file frame);
    #                        "" = the twin's femur (sim) or FemurR.stl of the anatomy folder
    c.anatomy.side = "right"

    c.models = ml_collections.ConfigDict()
    c.models.localiser = "localiser"  # a checkpoint folder, or a name under $MREG_MODELS_DIR, else mreg/shipped_models
    c.models.segmenter = "segmenter"
    c.models.tta = "none"  # test-time flips: none | h | hv
    # the camera's depth correction (.npz of mreg.data.depth_correction, e.g. experiments/depth_correction.py's),
    # applied to every frame's point map; "" = none
    c.depth_correction = ""

    # the registration's settings: the solvers' own defaults (one home each), overridable here
    c.field = ml_collections.ConfigDict(dict(voxel_mm=1.0, length_mm=120.0, margin_mm=15.0, cache_dir=""))
    c.icp = ml_collections.ConfigDict(ICPConfig()._asdict())  # the tracked frame-to-frame ICP
    c.icp.kernel = "huber"
    # c.icp.metric: the ICP's objective (tracked and initialisation): point_to_plane (the paper's) | point_to_point
    c.init = ml_collections.ConfigDict({k: v for k, v in GlobalConfig()._asdict().items() if k not in ("icp", "decision")})
    c.decision = ml_collections.ConfigDict(DecisionConfig()._asdict())

    c.tracking = ml_collections.ConfigDict()
    c.tracking.filter = "kalman"  # output pose: none (the registration) | moving_average (the paper's) | kalman
    c.tracking.moving_average_n = 5  # frames in the moving average
    c.tracking.point_stride = 2  # register every 2nd row and column of the crop (64 x 64 = 4,096 points)
    c.tracking.min_prob = 0.5  # pixels below this femur probability get weight 0
    c.tracking.weighting = "probability"  # the other points' ICP weight: probability (the paper's) | uniform (1)
    c.tracking.min_valid_pixels = 2000  # fewer valid depth pixels: the frame is flagged no_depth
    c.tracking.min_points = 150  # fewer segmented points: few_points, no registration
    c.tracking.local_restarts = 8  # starts about the prediction when the tracked registration is rejected
    c.tracking.local_restart_deg = 10.0
    c.tracking.gate_growth_mm_s = 150.0  # the prediction gates (decision.max_pred_*) widen by these per second
    c.tracking.gate_growth_deg_s = 60.0  # since the last accepted registration, beyond one frame
    c.tracking.max_coast_frames = 5  # rejected frames in a row before tracking is declared lost
    c.tracking.max_coast_s = 0.5
    c.tracking.extrapolate = True  # deliver the pose predicted to its delivery time (latency compensated)
    c.tracking.max_extrapolate_s = 0.1  # at most this far ahead

    c.kalman = ml_collections.ConfigDict(dict(
        accel_mm_s2=500.0, accel_deg_s2=100.0, init_speed_mm_s=200.0, init_speed_deg_s=60.0,
        meas_cov_scale=10.0, meas_floor_mm=0.3, meas_floor_deg=0.3,
    ))

    c.output = ml_collections.ConfigDict()
    c.output.overlay_every = 0  # write an overlay PNG every n-th frame (0 = none)
    c.output.viewer = "none"  # "rerun": log to rerun (DIR/track.rrd when no viewer is running)
    return c
