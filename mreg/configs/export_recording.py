"""`mreg export-recording`: frame records into a librealsense .db3 (data_specs/recording.md)."""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.depth_unit_mm = 0.1  # z16 depth unit of the recording; 0 = the records' own depth_unit_mm (0.1 where they have none)
    c.fps = 30             # the streams' nominal frame rate (the frames' own timestamps are written)
    return c
