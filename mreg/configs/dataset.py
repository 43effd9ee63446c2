"""`mreg make-dataset`: simulated captures like the paper's collection session, labelled automatically.

Default: small (4 sessions x 5 camera poses = 20 captures, 100 samples; a couple of minutes).
Full size (paper-like, >= 2,000 captures, >= 10,000 samples):
    --config.n_sessions=100 --config.poses_per_session=20 --config.n_samples=10000
"""

import ml_collections

from mreg.sim.defaults import sim_config


def get_config():
    c = sim_config()
    c.workers = 2  # worker processes ("local") or local Ray CPUs ("ray" without $RAY_ADDRESS)
    c.executor = "local"  # "local" (processes on this machine) | "ray" (a Ray cluster: $RAY_ADDRESS, else a local one)
    c.n_sessions = 4  # bench set-ups: each its own knee flexion, exposure, calibration, probe scan
    c.poses_per_session = 5  # camera poses per session (one capture each)
    c.n_samples = 100  # augmented samples (>= captures; the first n_captures are unaugmented)
    c.flexion_range_deg = (0.0, 100.0)
    c.exposure_range = (0.3, 1.0)
    c.distance_mm = (400.0, 1000.0)  # camera to the distal femur centre (mm, uniform); (300, 700) before the offset view
    c.cone_deg = 40.0
    c.scale_range = (0.9, 1.1)
    c.split_fractions = (0.6, 0.2, 0.2)

    c.labelling = ml_collections.ConfigDict()
    c.labelling.icp = True
    c.labelling.label_distance_mm = 8.0  # reach of the probe surface (nearest probe point): the bias at 1 m included
    c.labelling.surface_k = 6  # probe points (the nearest within that reach) whose tangent planes make the surface at a pixel
    c.labelling.surface_sigma_mm = 1.5  # their Gaussian weights' width
    c.labelling.average_frames = 8  # the camera held still this many frames (30 Hz); the labeller runs on their mean
    c.labelling.average_min_fraction = 0.25  # a pixel of the mean point map: valid in at least this share of them
    c.labelling.outside_mm = 0.3  # smallest gate above the probe surface (tissue on the bone lies above it)
    c.labelling.inside_mm = 3.0  # gate below it
    c.labelling.min_normal_cos = 0.7  # point-map normal vs probe-surface normal (drops wound walls)
    c.labelling.smooth_px = 3  # window over which the signed offset is averaged
    c.labelling.noise_mm_at_500 = 0.2  # window-averaged depth noise at 500 mm (z^2 law): widens the gate with range
    c.labelling.noise_k = 1.0  # gate = max(outside_mm, noise_k * noise(z))
    c.labelling.detrend = True  # remove a robust image-plane fit of the offsets (camera bias, residual tilt)
    c.labelling.detrend_degree = 4  # > 1: then a robust polynomial of this degree over the pixels (the bias's ripples)
    c.labelling.fill_outside_mm = 2.5  # fill the mask's holes whose pixels lie within this of the surface
    c.labelling.min_component_px = 50  # drop smaller connected components
    c.labelling.prior_rot_deg = c.tracker.calib_rot_err_deg  # ICP prior: the calibration's expected error (rotation)
    c.labelling.prior_trans_mm = c.tracker.calib_trans_err_mm  # and translation
    c.labelling.icp_noise_mm = 4.0  # residual scale of the alignment's data term against the prior
    c.labelling.icp_min_normal_cos = 0.9  # probe-surface normal vs point-map normal for an ICP correspondence
    c.labelling.icp_behind_mm = 1.5  # ICP kernel width for probe points behind the depth surface (may be hidden under tissue)
    c.labelling.colour_refine = True  # move the label's edge onto the colour image's edges (refine_with_colour)
    c.labelling.colour_band_px = 4  # it relabels only pixels within this of the depth label's edge
    c.labelling.colour_prior_per_px = 4.0  # cost per px of distance from the depth label's edge for relabelling a pixel
    c.labelling.colour_edge_weight = 10.0  # cost of the cut per px of edge in uniform colour
    c.labelling.colour_edge_beta = 4.0  # how sharply a colour step lowers that cost (x 1 / (2 mean squared step))
    c.labelling.colour_depth_weight = 4.0  # weight of each pixel's own depth test (labelling.depth_vote) in the cut
    c.labelling.min_valid_fraction = 0.05  # of the 160x160 ROI, else the capture is skipped
    return c
