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
