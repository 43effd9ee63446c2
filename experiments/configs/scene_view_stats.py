"""`experiments/scene_view_stats.py`: the wound's clutter and the capture views over dataset-like sessions.

The sessions' scenes and views as mreg/configs/dataset.py draws them (its seed, flexion
and exposure ranges, scene and view settings), ``sessions`` x ``poses`` views.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.sessions = 20  # dataset sessions (scenes)
    c.poses = 3  # camera views per session
    c.frames = 0  # full frames (capture_frame) of session 0 timed; 0: none
    c.previews = 4  # shaded preview PNG of the first view of this many first sessions
    c.tidy = False  # True: the scene and views of before (scene.clutter False, 2 retractors, centred view at 300-700 mm)
    return c
