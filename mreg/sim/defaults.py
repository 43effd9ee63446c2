"""Default simulator settings shared by the simulate and dataset experiment configs."""

import ml_collections


def sim_config():
    """ConfigDict of the digital twin: camera, knee, scene, tracker (defaults are the contract)."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.anatomy_dir = ""  # "" -> $MREG_ANATOMY_DIR or ../shared/data/anatomy
    c.parametric_femur = False  # use the built-in parametric bones instead of meshes

    c.camera = ml_collections.ConfigDict()
    c.camera.width = 640  # the pipeline's default D415 mode (640x360)
    c.camera.height = 360
    c.camera.noise = True  # D415 noise model on (its defaults are part of the contract)
    c.camera.device_seed = 415  # one physical D415: fixes its distortion (bias) field
    c.camera.align = "resample"  # "resample" (exact with noise off) | "rs_align" (librealsense's splat)
    c.camera.colour_worker = "thread"  # "process": colour camera rendered + shaded in a child process (lower latency
    #                                     for many frames of one bench; colour_process.py)
    c.camera.cast = "adaptive"  # "adaptive" (rays for a quarter to a third of the pixels, the rest filled on one triangle) | "exact"

    c.knee = ml_collections.ConfigDict()
    c.knee.side = "right"
    c.knee.flexion_deg = 30.0
    c.knee.patella = "everted"

    c.scene = ml_collections.ConfigDict()
    c.scene.exposure = 0.7  # 0 small window .. 1 maximum exposure
    c.scene.n_retractors = 2

    c.tracker = ml_collections.ConfigDict()
    c.tracker.fiducial_noise_mm = 0.1  # marker-origin RMS of the optical tracker
    c.tracker.calib_rot_err_deg = 0.5  # hand-eye calibration error (T_camMarker_cam)
    c.tracker.calib_trans_err_mm = 1.0
    c.tracker.probe_points = 1500
    c.tracker.probe_tip_noise_mm = 0.25
    return c
