"""Default simulator settings shared by the simulate and dataset experiment configs."""

import ml_collections


def sim_config():
    """ConfigDict of the digital twin: camera, knee, scene, tracker (defaults are the contract)."""
    c = ml_collections.ConfigDict()
    c.seed = 0

    c.anatomy = ml_collections.ConfigDict()
    c.anatomy.dir = ""  # the anatomy folder; "" -> $MREG_ANATOMY_DIR or ../shared/data/anatomy (runs record it resolved)
    c.anatomy.femur = ""  # "" = each capture session draws its femur from `population`; a path (STL/PLY/OBJ, m or mm,
    #                       any file frame; absolute, or relative to the working directory or to `dir`) = that femur,
    #                       undeformed, in every session (refused when its side differs from knee.side)
    c.anatomy.femur_axes = ""  # for `femur`: "" = its axes found from its shape; "SUPERIOR,ANTERIOR" signed file axes
    #                            (e.g. "+z,+x" FemurR.stl, "+z,-y" BodyParts3D, "+y,+z") for an ambiguous mesh
    c.anatomy.population = ("FemurR.stl", "femurs/bp3d_taro_femur_r.stl")  # femur meshes relative to `dir`: the
    #                       Visible Human Female femur and a BodyParts3D femur (another person, CC BY-SA, never copied)
    c.anatomy.held_out = ()  # population entries excluded from the draw (leave-one-femur-out training)
    c.anatomy.parametric = False  # the built-in parametric bones instead of meshes (the shape still applies)
    c.anatomy.shape = ml_collections.ConfigDict()  # per-session deformation of the drawn femur (femur_shape.py)
    c.anatomy.shape.enabled = True
    c.anatomy.shape.ml_scale = (0.9, 1.1)  # mediolateral scale factor range
    c.anatomy.shape.ap_scale = (0.9, 1.1)  # anteroposterior scale factor range
    c.anatomy.shape.length_scale = (0.92, 1.08)  # scale factor range along the long axis
    c.anatomy.shape.warp_amplitude_mm = (0.0, 2.5)  # RMS of the smooth random displacement field, mm
    c.anatomy.shape.warp_length_mm = 80.0  # its length scale, mm
    c.anatomy.shape.condyle_scale = (-0.08, 0.08)  # relative radial growth of each posterior condyle
    c.anatomy.shape.trochlea_depth_mm = (-1.5, 1.5)  # trochlear groove deepened (+) or flattened (-), mm
    c.anatomy.shape.osteophytes = (0, 4)  # count range (inclusive) of marginal osteophytes
    c.anatomy.shape.osteophyte_size_mm = (1.0, 4.0)  # their height (= width), mm
    c.anatomy.shape.varus_valgus_deg = (-5.0, 5.0)  # distal coronal angulation, + varus, deg

    c.camera = ml_collections.ConfigDict()
    c.camera.width = 640  # the pipeline's default D415 mode (640x360)
    c.camera.height = 360
    c.camera.noise = True  # D415 noise model on (its defaults are part of the contract)
    c.camera.device_seed = 415  # one physical D415: fixes its distortion (bias) field
    c.camera.align = "resample"  # "resample" (exact with noise off) | "rs_align" (librealsense's splat)
    c.camera.colour_worker = "thread"  # "process": colour camera rendered + shaded in a child process (lower latency
    #                                     for many frames of one bench; colour_process.py)
    c.camera.cast = "adaptive"  # "adaptive" (rays for a quarter to a third of the pixels, the rest filled on one triangle) | "exact"
    # Motion effects of a frame captured while the scene moves (a FrameMotion: the hand-held protocol).
    # Both D415 imagers are rolling shutter (colour and depth sensors are OV2740s; the global-shutter
    # depth imagers are the D435's). Off (enabled = False): frames rendered at one instant.
    c.camera.motion = ml_collections.ConfigDict()
    c.camera.motion.enabled = True
    c.camera.motion.colour_readout_ms = 25.0  # top-to-bottom row readout of the colour image (< the 33 ms frame period)
    c.camera.motion.depth_readout_ms = 25.0  # the same for the depth imagers (read out in step)
    c.camera.motion.colour_exposure_ms = 10.0  # colour exposure (motion blur along the image-space smear)
    c.camera.motion.depth_exposure_ms = 8.0  # depth imagers' exposure (depth invalid where the smear crosses a depth edge)
    c.camera.motion.depth_colour_offset_ms = (-8.0, 8.0)  # depth frame time - colour frame time, drawn per session (the
    #                                                        streams are matched by timestamps: up to half a frame at 60 Hz)
    c.camera.motion.bands = 8  # row bands a rolling-shutter image is rendered in (1..H/4)
    c.camera.motion.blur_samples_max = 9  # most samples along a smear (2 .. ; one per pixel of smear below it)
    c.camera.motion.depth_smear_edge_mm = 10.0  # a depth pixel is invalid where the depth along its smear spans more than this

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
    c.scene.n_retractors = -1  # retractors on the wound rim: -1 a number drawn per session in retractor_count_range, else this many
    c.scene.clutter = True  # the props of mreg/sim/props.py (hands, marker, sponges, suction, ...); False (with
    #                         n_retractors = 2, view = "centred"): the tidy scene (TIDY_OVERRIDES)
    c.scene.retractor_count_range = (0, 4)  # (low, high) inclusive, when n_retractors = -1
    c.scene.retractor_shapes = ("hohmann", "rake", "rod")  # shapes drawn for each retractor (clutter on)
    c.scene.n_hands_max = 2  # gloved hands per session: 0 .. n_hands_max, uniform
    c.scene.hand_cover_range = (0.0, 0.3)  # fraction of the wound opening the hands cover (along the wound's normal)
    c.scene.hand_hold_prob = 0.4  # a hand holds a retractor's grip (when a free one is there) instead of resting on the margin
    c.scene.femur_marker = True  # the tracker's femur marker (pins, clamp, array, spheres) where the bench mounts it
    c.scene.n_sponges_max = 3  # gauze sponges per session: 0 .. n_sponges_max, uniform
    c.scene.sponge_blood_prob = 0.5  # a sponge is blood-soaked
    c.scene.suction_prob = 0.6  # a Yankauer suction tip and tube are in the wound
    c.scene.wound_contents = True  # menisci on the plateau and the infrapatellar fat pad
    c.scene.expose_patella = True  # the incision widens laterally over the everted patella (its cartilage in the wound)
    c.scene.patella_margin_mm = (0.0, 20.0)  # how far past the everted patella's centre the widened incision reaches (mm, uniform)
    c.scene.incision_distal_mm = (0.0, 40.0)  # the arthrotomy runs on distally by this much (mm, uniform): the plateau shows
    c.scene.drape_materials = ("drape", "drape_blue", "drape_green")  # drape colours drawn per session (teal, blue, green)
    c.scene.room = True  # floor, walls, ceiling and OR equipment instead of a void
    c.scene.wall_distance_mm = (2500.0, 4500.0)  # each wall's distance from the knee (mm, uniform)
    c.scene.equipment_distance_mm = (1500.0, 4000.0)  # OR equipment's distance from the knee (mm, uniform)
    c.scene.floor_below_table_mm = (800.0, 1000.0)  # table-top height above the floor (mm, uniform)
    c.scene.view = "offset"  # capture poses: "offset" puts the distal femur centre at a random pixel of the central
    #                          view_fraction of the image; "centred" aims the camera at it (the tidy bench's views)
    c.scene.view_fraction = 0.6  # the central share of the image width and height the distal centre lands in ("offset")
    c.scene.view_distance_power = 4.0  # "offset": camera distance density ~ d**power on distance_mm (0 uniform, 2 uniform
    #                                    over the shell's volume); 4 gives the paper's femur share of the 128 crop (~0.075)

    # The colour camera's view of the wound (shading.py; drawn per capture session into shading.SessionColour).
    c.colour = ml_collections.ConfigDict()
    c.colour.enabled = True  # False: one fixed colour per material, lit from the camera (no per-session draw)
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


# The tidy bench: one femur as in its file, one D415 unit, the fixed colours, no clutter, the camera
# aimed at the knee from 300-700 mm, no motion effects, the hand-held leg moved as a whole. Overrides
# of sim_config() (and of the simulate config's protocol blocks): for ablations, and for tests of
# mechanics that need registrations the decision accepts.
TIDY_OVERRIDES = (
    "anatomy.population=('FemurR.stl',)", "anatomy.shape.enabled=False", "camera.device.population=False",
    "colour.enabled=False", "scene.clutter=False", "scene.n_retractors=2", "scene.view=centred",
    "camera.motion.enabled=False",
)
TIDY_PROTOCOL_OVERRIDES = ("static.distance_mm=(300.0, 700.0)", "hand_held.leg_only=False", "hand_held.lift_deg=0.0",
                           "hand_held.flexion_amplitude_deg=0.0")


def tidy_overrides(prefix="", protocol=True):
    """TIDY_OVERRIDES (and, with ``protocol``, TIDY_PROTOCOL_OVERRIDES) under ``prefix`` (e.g. "sim." in a track config)."""
    return [prefix + o for o in TIDY_OVERRIDES + (TIDY_PROTOCOL_OVERRIDES if protocol else ())]
