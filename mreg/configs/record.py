"""`mreg record`: a live D415 into OUT/recording.db3 (data_specs/recording.md).

The camera mode is the pipeline's default (640x360 at 30 fps, depth z16 + colour rgb8).
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.camera = ml_collections.ConfigDict(dict(
        serial="",                # "" = the first camera found
        width=640,
        height=360,
        fps=30,
        visual_preset="default",  # a librealsense rs400 visual preset: default | high_accuracy | high_density | ...
        timeout_ms=5000,          # no frameset for this long = camera lost
    ))
    c.n_frames = 0      # frames to record; 0 = record for `seconds`
    c.seconds = 10.0    # wall-clock duration when n_frames is 0
    return c
