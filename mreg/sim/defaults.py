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

    # A population of D415 units (mreg/sim/d415_device.py): each capture session draws its unit from
    # np.random.default_rng([seed, session, 183]); ranges (low, high) are drawn uniformly per unit.
    c.camera.device = ml_collections.ConfigDict()
    c.camera.device.population = True  # False: every session the single unit of device_seed (0.5 mm bias), none of below
    c.camera.device.units = 0  # 0: a new unit per session; N > 0: sessions draw from a pool of N units (revisited)
    c.camera.device.bias_rms_mm = (0.5, 2.0)  # RMS of the bias field at 500 mm (grows as z^2: a disparity offset)
    c.camera.device.ring_fraction = (0.2, 0.6)  # share of the bias variance in rings about the principal point
    c.camera.device.ring_wavelength = (0.06, 0.15)  # ring period in normalised radius (x/z): 28-70 px at 640x360
    c.camera.device.drift_rms_mm = (0.05, 0.2)  # slow drift of the bias at 500 mm (0 at t = 0, up to 2x at half a period)
    c.camera.device.drift_period_s = (300.0, 1800.0)  # period of the drift (warm-up, temperature)
    # under-surface bias (mm, along the ray: reads deeper) by material; materials not named: 0
    c.camera.device.subsurface_mm = ml_collections.ConfigDict(dict(
        bone=0.1, cartilage=0.45, skin=1.0, fat=1.15, muscle=0.9, remnant=0.7, metal=0.0, drape=0.2))
    c.camera.device.subsurface_scale = (0.7, 1.3)  # per-unit factor on subsurface_mm (projector power, wavelength)
    c.camera.device.wetness = (0.5, 1.0)  # how wet the wound is in the session (0: no wet holes)
    c.camera.device.wet_shininess = 16.0  # lobe exponent of the wet film's mirror reflection (broad: coherent blobs)
    c.camera.device.wet_threshold = 0.3  # wetness * specularity * (n.h)^k * patch above this: invalid
    c.camera.device.wet_patch_sigma = 0.5  # log-normal patchiness of the wet film, drawn per frame
    c.camera.device.wet_patch_grid = (4, 6)  # (rows, cols) of the per-frame patch field's coarse grid
    c.camera.device.edge_fattening_px = (1, 3)  # nearer surface spills this many px (integer, drawn) over a depth edge
    c.camera.device.extrinsic_rot_err_deg = (0.1, 0.3)  # depth-to-colour calibration error: rotation (random axis)
    c.camera.device.extrinsic_trans_err_mm = (0.5, 1.0)  # ... and translation (random direction)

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
