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

    # The colour camera's view of the wound (shading.py; drawn per capture session into shading.SessionColour).
    c.colour = ml_collections.ConfigDict()
    c.colour.enabled = True  # False: today's fixed-colour shader with the light on the camera (bit-identical frames)
    c.colour.smooth_normals = True  # shade with vertex normals interpolated at the hit (False: faceted triangles)
    c.colour.embalmed_range = (0.0, 1.0)  # tissue state drawn uniformly: 0 fresh-frozen .. 1 embalmed (desaturated, brownish grey)
    c.colour.albedo_jitter = 0.08  # per-session relative std of each tissue's brightness (half of it per channel: hue), person to person
    c.colour.bone_pink_range = (0.0, 0.4)  # share of the pink hue of marrow and blood in fresh bone (fading to none when embalmed)
    c.colour.cartilage_grey_range = (0.0, 1.0)  # cartilage 0 yellow-white .. 1 grey (worn, embalmed)
    c.colour.blood_cover_range = (0.0, 0.6)  # fraction of the bone under blood films (fixed to the bone's surface)
    c.colour.margin_mm_range = (2.0, 6.0)  # width over which bone and soft tissue colours blend where they meet (mm)
    c.colour.n_lights_range = (1, 2)  # world-fixed operating lights per session (inclusive)
    c.colour.light_distance_mm_range = (800.0, 1500.0)  # operating light to the knee (mm)
    c.colour.light_tilt_deg_range = (10.0, 45.0)  # operating light's direction from the knee, from straight up (deg)
    c.colour.camera_light_probability = 0.3  # chance that a session also has a light beside the camera (headlight)
    c.colour.ambient_range = (0.08, 0.2)  # room and bounce light (drapes, bone), relative to the main operating light
    c.colour.shadow_residual_range = (0.2, 0.6)  # share of an operating light still reaching its cast shadow (light
    #                                              heads of 0.5-0.7 m: shadow dilution)
    c.colour.shadows = True  # cast shadows: shadow rays from the surface to each world-fixed light
    c.colour.shadow_step_px = 2  # shadow rays on every n-th pixel in each direction, interpolated between (soft edges)
    c.colour.exposure_target_range = (0.13, 0.22)  # auto exposure: mean linear brightness of the metered centre
    c.colour.exposure_drift = 0.03  # per-frame relative std of the exposure gain (auto-exposure hunting)
    c.colour.white_balance_range = 0.08  # per-session white balance error: each of R, B off by up to +-this (relative)
    c.colour.white_balance_drift = 0.01  # per-frame relative std of R and B gains
    c.colour.blur_px_range = (0.4, 0.9)  # optics + demosaicing: Gaussian PSF sigma at 640 px width (scaled with width)
    c.colour.noise_dn = 2.0  # read noise std (8-bit levels), plus shot noise 0.08 sqrt(level)
    c.colour.yuyv = True  # the D415 colour stream is YUYV 4:2:2: two horizontal neighbours share one chroma

    c.tracker = ml_collections.ConfigDict()
    c.tracker.fiducial_noise_mm = 0.1  # marker-origin RMS of the optical tracker
    c.tracker.calib_rot_err_deg = 0.5  # hand-eye calibration error (T_camMarker_cam)
    c.tracker.calib_trans_err_mm = 1.0
    c.tracker.probe_points = 1500
    c.tracker.probe_tip_noise_mm = 0.25
    return c
