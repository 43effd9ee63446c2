"""`experiments/bench_simulate.py`: seconds per simulated frame, one at a time and from parallel workers.

The frames are those of mreg/configs/simulate.py at 1280x720 and 640x360 (300 probe
points, a static protocol at 450-550 mm).
"""

import os

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.repeats = 9  # timed frames per image size (after one warm-up frame); the median and minimum are reported
    c.processes = len(os.sched_getaffinity(0))  # pinned worker processes of the throughput run (one per CPU); 0: skip it
    c.throughput_frames = 12  # timed frames per worker process (after one warm-up frame)
    c.cast = "adaptive"  # camera.cast: "adaptive" (the simulator's cast) | "exact" (one ray per pixel)
    return c
