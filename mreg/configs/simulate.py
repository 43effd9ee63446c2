"""`mreg simulate`: the static protocol of the paper's stage 1, small by default.

2 camera poses x 5 frames = 10 frames at 640x360 (the pipeline's default mode).
Set `protocol='hand_held'` for the stage-2 knee motion about the hip.
"""

import ml_collections

from mreg.sim.defaults import sim_config


def get_config():
    c = sim_config()
    c.workers = 2  # processes for frame generation (1 = in-process)
    c.previews = True  # PNG previews (rgb, depth colour map, label overlay)
    c.protocol = "static"  # "static" | "hand_held"

    c.static = ml_collections.ConfigDict()
    c.static.n_poses = 2
    c.static.frames_per_pose = 5
    c.static.distance_mm = (400.0, 1000.0)  # camera to the distal femur centre (mm, uniform)
    c.static.cone_deg = 35.0

    c.hand_held = ml_collections.ConfigDict()
    c.hand_held.duration_s = 45.0
    c.hand_held.motion_seed = -1  # the hand-held motion's random draw; -1 = the bench's seed
    c.hand_held.fps = 30.0
    c.hand_held.amplitude_deg = (15.0, 12.0, 8.0)  # peak swing, swing, axial twist
    c.hand_held.frequency_range_hz = (0.05, 1.0)  # band of the random sinusoids that make each rotation
    c.hand_held.max_speed_mm_s = 200.0  # the distal centre's peak speed is capped (the motion slowed) here
    c.hand_held.tracker_time_offset_s = 0.0
    c.hand_held.camera_distance_mm = 500.0
    c.hand_held.flexion_amplitude_deg = 15.0  # the knee flexes and extends slowly within knee.flexion_deg +- this
    c.hand_held.flexion_frequency_range_hz = (0.05, 0.3)  # band of the flexion's random sinusoids
    c.hand_held.lift_deg = 15.0  # the leg starts lifted about the hip by this (the knee ~12 cm off the table)
    c.hand_held.leg_only = True  # table, drape sheet and rig stay put in the world (False: they move with the femur)
    return c
