"""One simulated capture: the bench set-up (knee, scene, camera, tracker, probe) and its frames.

``make_bench(cfg, session)`` builds what stays fixed during a capture session;
``capture_frame(bench, T_world_cam, T_world_femur, ...)`` renders one frame record
(data_specs/frame_record.md). The frame's camera is the colour camera: depth is
measured by the D415's depth imager (with its noise and invalid pixels) and
re-sampled onto the colour pixels, as ``rs.align(rs.stream.color)`` gives it.
``capture_burst`` gives the frames of a camera and knee held still (one render, a D415
measurement per frame). ``capture_frame(bench, None, None, motion=...)`` captures a frame
during a motion (rolling shutter, exposure blur, depth-colour time offset, the leg posed apart
from the world-fixed parts: mreg/sim/motion_effects.py).
"""

from __future__ import annotations

import atexit
import concurrent.futures
import dataclasses
import functools
import weakref

import cv2
import numpy as np

from mreg.geometry.se3_np import look_at
from mreg.sim import anatomy, d415, d415_device, d415_noise, motion_effects, optical_tracker, scene as scenelib
from mreg.sim.blocks import block_rows, hit_column_span
from mreg.sim.leg import leg_axes
from mreg.sim.render import GroupedRaycaster, SceneRaycaster, blocked_segments, camera_grid, render_view
from mreg.sim.scene_parts import MATERIALS
from mreg.sim.shading import draw_session_colour, render_fields, shade_rgb, shade_session


DEPTH_FIELDS = ("normal_cam", "material")  # what the D415 model needs from the depth imager's view
COLOUR_FIELDS = ("normal_cam", "normal_scene", "material", "label")  # labels + shading
LIGHT_POS_DEPTH_MM = np.array([0.0, -120.0, -30.0])  # the surgical light near the camera, from above (depth frame)


@dataclasses.dataclass(frozen=True, eq=False)
class Bench:
    """What stays fixed during one capture session (one knee set-up on the rig)."""

    session: int
    knee: anatomy.Knee
    exposure: float
    parts: list  # SceneMesh, femur frame
    cam: d415.D415
    noise_cfg: object
    T_world_tracker: np.ndarray
    T_camMarker_cam: np.ndarray  # true hand-eye transform
    T_camMarker_cam_calibrated: np.ndarray  # as the bench's calibration found it (with error)
    T_femurMarker_femur: np.ndarray  # true marker mount (unknown to the method)
    probe_points_femurMarker: np.ndarray  # (N, 3) digitised femur surface, marker frame
    tracker_model: optical_tracker.TrackerModel
    camera_marker: optical_tracker.Marker
    femur_marker: optical_tracker.Marker
    align: str  # "resample" | "rs_align"
    adaptive_cast: bool = True  # render.render_view(adaptive=...): fill pixels between samples on one triangle
    colour_worker: str = "thread"  # "thread" | "process": where the colour camera is rendered and shaded
    motion_effects: object = None  # motion_effects.MotionEffects (cfg.camera.motion), for frames of a FrameMotion
    knee_at: object = None  # knee_at(flexion_deg=...) -> anatomy.Knee of this bench's bones at another flexion
    colour: object = None  # shading.SessionColour (c.colour); None: today's fixed-colour shader
    device: object = None  # d415_device.D415Unit of the capture session (None: noise_cfg's single unit, no device effects)


def make_bench(cfg, session=0, *, flexion_deg=None, exposure=None, seed=None):
    """Build the fixed set-up of a capture session from a simulate/dataset config."""
    seed = int(cfg.seed if seed is None else seed)
    rng = np.random.default_rng([seed, session, 7])
    knee = anatomy.session_knee(cfg, session, flexion_deg=flexion_deg, seed=seed)
    exposure = float(cfg.scene.exposure if exposure is None else exposure)
    parts = scenelib.build_scene(knee, exposure=exposure, n_retractors=int(cfg.scene.n_retractors), seed=seed * 1000 + session,
                                 clutter=cfg.scene, clutter_key=(seed, session))
    cam = d415.d415(int(cfg.camera.width), int(cfg.camera.height))
    noise_cfg = d415_noise.default_noise_config()
    noise_cfg.enabled = bool(cfg.camera.noise)
    noise_cfg.device_seed = int(cfg.camera.device_seed)  # one D415 per bench

    fr = knee.femur_frame
    tr = cfg.tracker
    model = optical_tracker.TrackerModel.for_marker_rms(float(tr.fiducial_noise_mm), 4)
    T_camMarker_cam = optical_tracker.default_T_camMarker_cam()
    T_cal = optical_tracker.perturb_calibration(T_camMarker_cam, float(tr.calib_rot_err_deg), float(tr.calib_trans_err_mm), rng)
    fem = knee.meshes["femur"]
    T_femurMarker_femur = optical_tracker.femur_marker_mount(fem.vertices, fr.head_centre, fr.distal_centre,
                                                 lateral_dir=fr.lateral_axis, anterior_dir=fr.anterior_axis)
    # The tracker stands above and beyond the foot of the table, looking at the knee.
    axes = leg_axes(knee)
    target = fr.distal_centre
    distal_dir = (fr.distal_centre - fr.head_centre) / np.linalg.norm(fr.distal_centre - fr.head_centre)
    eye = target + 1500.0 * axes.up + 600.0 * distal_dir
    T_world_tracker = look_at(eye, target, axes.thigh_up)
    n_probe = int(tr.probe_points)
    surf = scenelib.exposed_femur_points(knee, exposure=1.0, n=8 * n_probe, seed=seed * 1000 + session,
                                         clutter=cfg.scene, clutter_key=(seed, session),
                                         n_retractors=int(cfg.scene.n_retractors))
    P_f = optical_tracker.digitise(surf, None, n_probe, T_femurMarker_femur, rng=rng, tip_noise_mm=float(tr.probe_tip_noise_mm))
    return Bench(session=session, knee=knee, exposure=exposure, parts=parts, cam=cam, noise_cfg=noise_cfg,
                 T_world_tracker=T_world_tracker, T_camMarker_cam=T_camMarker_cam, T_camMarker_cam_calibrated=T_cal,
                 T_femurMarker_femur=T_femurMarker_femur, probe_points_femurMarker=P_f, tracker_model=model,
                 camera_marker=optical_tracker.default_camera_marker(), femur_marker=optical_tracker.default_femur_marker(),
                 align=str(cfg.camera.align),
                 adaptive_cast=_cast_mode(cfg.camera.cast),
                 colour_worker=_colour_worker_mode(cfg.camera.colour_worker),
                 motion_effects=motion_effects.motion_effects_config(cfg.camera.motion, seed, session),
                 knee_at=functools.partial(anatomy.session_knee, cfg, session, seed=seed),
                 colour=draw_session_colour(cfg.colour, seed, session, fr.distal_centre, axes.up),
                 device=d415_device.draw_unit(cfg.camera.device, seed, session, noise_cfg, MATERIALS))


def _colour_worker_mode(mode):
    if mode not in ("thread", "process"):
        raise ValueError(f"camera.colour_worker must be 'thread' or 'process', got {mode!r}")
    return str(mode)


def _cast_mode(cast):
    """True for camera.cast = "adaptive", False for "exact" (every pixel ray cast)."""
    if cast not in ("adaptive", "exact"):
        raise ValueError(f"camera.cast must be 'adaptive' or 'exact', got {cast!r}")
    return cast == "adaptive"


def raycaster_for(bench, T_world_femur):
    """A SceneRaycaster of the bench's scene posed with T_world_femur (reuse it while the leg is still)."""
    return SceneRaycaster(bench.parts, T_world_scene=np.asarray(T_world_femur, np.float64))


def occlusion_candidates(depth_exact, cam, slack_px=1.0, min_slack_px=0.1, kink_k=8.0):
    """(H, W) bool: depth pixels that may be hidden from the right imager (stereo occlusion).

    With the right imager at +x, the line of sight from the point at pixel u (disparity
    d = fB/z) to the right imager crosses pixel u + j at disparity d + j. It is blocked
    when some surface there is nearer: d_img(u + j) > d + j for a j in 1..k. With
    e(u) = d_img(u) - u this is max_j e(u + j) > e(u): one running maximum (cv2.dilate).
    Between two samples the surface may rise above the straight line through them, so each
    sample x carries a slack: ``min_slack_px`` plus ``kink_k`` times the largest |second
    difference| of d at x - 1, x, x + 1 (a kink or a step between samples), capped at
    ``slack_px`` (what a step at an occluder's edge needs). Smooth surfaces thus get a small slack
    and only depth edges and creases the full one; pixels within the slack are returned, to be ray
    cast exactly. (A uniform 1 px slack flags about a third of a view, this 5-6 %.)
    """
    z = np.asarray(depth_exact, np.float32)
    fb = np.float32(cam.focal_baseline)
    d = np.where(z > 0, fb / np.where(z > 0, z, 1.0), 0.0).astype(np.float32)
    H, W = z.shape
    e = d - np.arange(W, dtype=np.float32)[None, :]
    k = int(np.clip(np.ceil(d.max(initial=0.0)) + 2, 2, W))
    kink = np.full_like(d, np.float32(slack_px))  # the image's first and last columns: the full slack
    if W > 2:
        kink[:, 1:-1] = np.abs(d[:, 2:] - 2 * d[:, 1:-1] + d[:, :-2])
    kink = cv2.dilate(kink, np.ones((1, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    slack = np.minimum(np.float32(min_slack_px) + np.float32(kink_k) * kink, np.float32(slack_px))
    # running max of e + slack over columns u+1 .. u+k: dilate with the anchor at the kernel's left
    # end, over e + slack shifted one column left
    e_next = np.full_like(e, -np.inf)
    e_next[:, :-1] = e[:, 1:] + slack[:, 1:]
    max_right = cv2.dilate(e_next, np.ones((1, k + 1), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT,
                           borderValue=-np.inf)
    return (z > 0) & (max_right > e)


def occlusion_mask(rc, T_world_depth, depth_exact, cam, nthreads=0):
    """(H, W) bool: depth pixels hidden from the right imager (the stereo occlusion band).

    Only ``occlusion_candidates`` are ray cast (right imager -> point). The image-space
    pre-test sees occluders through the depth image's samples, so a point hidden only by
    geometry finer than a pixel (a thin occluder, a sub-pixel bump) can be missed (measured on
    six views each: 0.09 % of the band at 1280x720, 0.32 % at 640x360; a uniform 1 px slack,
    which casts six times as many pixels, 0.07 % / 0.25 %).
    """
    cand = occlusion_candidates(depth_exact, cam)
    out = np.zeros(cand.shape, bool)
    v, u = np.nonzero(cand)
    if len(v) == 0:
        return out
    xn, yn = camera_grid(cam.K_depth, cam.depth.width, cam.depth.height)
    z = depth_exact[v, u].astype(np.float32, copy=False)
    p = (xn[u] * z, yn[v] * z, z)  # depth-frame points of the candidates, as columns
    out[v, u] = blocked_segments(rc, T_world_depth, cam.right_imager_origin_mm, p, tol_mm=0.5, nthreads=nthreads)
    return out


def _resample_to_colour(colour_view, depth_exact, depth_meas, valid_d, cam, visible_tol_mm=2.0):
    """Depth measured by the depth imager, re-sampled at the surface points the colour pixels see.

    Each colour pixel's surface point P_c = z (xn, yn, 1) (colour frame) is moved into the depth
    frame, P_d = R P_c + t (``T_depth_colour``), and looked up at its nearest depth pixel: valid
    if that pixel is valid and sees the same surface (not occluded from the depth imager). The
    pixel's measurement error (measured - exact z) is applied along the depth ray:
    P_meas = s P_d with s = 1 + err / z_d, i.e. P_c + (s - 1) (P_c - c) in the colour frame, c the
    depth imager's centre there (``T_colour_depth``'s translation). With noise off (err = 0) the
    point is the colour pixel's exact hit. Row blocks (only the columns between the block's first
    and last hit), float32 (~1e-4 mm at 1 m).
    Returns (xyz_colour (H, W, 3) float32, valid (H, W) bool).
    """
    f32 = np.float32
    hit_all, z_all = colour_view["hit"], colour_view["depth_mm"]
    Hc, Wc = hit_all.shape
    Hd, Wd = depth_exact.shape
    xn, yn = camera_grid(cam.K_colour, Wc, Hc)
    T, Kd = cam.T_depth_colour, cam.K_depth
    R, t = [[f32(x) for x in row] for row in T[:3, :3]], [f32(x) for x in T[:3, 3]]
    c = [f32(x) for x in cam.T_colour_depth[:3, 3]]
    fx, cx, fy, cy = f32(Kd[0, 0]), f32(Kd[0, 2]), f32(Kd[1, 1]), f32(Kd[1, 2])
    z_ex_all, z_meas_all, valid_all = depth_exact.reshape(-1), depth_meas.reshape(-1), valid_d.reshape(-1)
    xyz = np.zeros((Hc, Wc, 3), np.float32)
    valid = np.zeros((Hc, Wc), bool)
    rows = block_rows(Wc)
    for r0 in range(0, Hc, rows):
        r1 = min(Hc, r0 + rows)
        c0, c1 = hit_column_span(hit_all[r0:r1])
        if c1 <= c0:
            continue
        px_ = np.s_[r0:r1, c0:c1]
        zc = z_all[px_]
        xc, yc = xn[None, px_[1]] * zc, yn[r0:r1, None] * zc
        pd = [xc * R[i][0] + yc * R[i][1] + zc * R[i][2] + t[i] for i in range(3)]  # depth frame
        zd = pd[2]
        zs = np.where(zd > 1e-6, zd, f32(np.nan))
        with np.errstate(invalid="ignore"):
            u = np.rint(pd[0] / zs * fx + cx)
            v = np.rint(pd[1] / zs * fy + cy)
            inside = hit_all[px_] & (u >= 0) & (u < Wd) & (v >= 0) & (v < Hd)
        pix = np.where(inside, v * f32(Wd) + u, f32(0.0)).astype(np.intp)  # exact: H W < 2**24
        z_ex = z_ex_all[pix]
        # the depth pixel sees this surface point, not a nearer occluder (slope allowance for the
        # up-to-half-pixel offset between the point and the depth pixel's centre)
        ok = inside & (np.abs(z_ex - zd) < f32(visible_tol_mm) + f32(0.004) * zd) & valid_all[pix]
        ds = (z_meas_all[pix] - z_ex) / np.where(ok, zd, f32(1.0))  # s - 1
        out = xyz[px_]
        for i, p_i in enumerate((xc, yc, zc)):
            q = (p_i - c[i]) * ds
            q += p_i
            np.copyto(out[..., i], q, where=ok)
        valid[px_] = ok
    return xyz, valid


def _measure_markers(bench, T_world_cam, T_world_femur, rng):
    T_tracker_world = np.linalg.inv(bench.T_world_tracker)
    T_tracker_camMarker = T_tracker_world @ T_world_cam @ np.linalg.inv(bench.T_camMarker_cam)
    T_tracker_femurMarker = T_tracker_world @ T_world_femur @ np.linalg.inv(bench.T_femurMarker_femur)
    m_cam = optical_tracker.measure_marker(T_tracker_camMarker, bench.camera_marker, bench.tracker_model, rng)
    m_fem = optical_tracker.measure_marker(T_tracker_femurMarker, bench.femur_marker, bench.tracker_model, rng)
    return np.asarray(m_cam, np.float64), np.asarray(m_fem, np.float64)


_WORKER = []


def _worker():
    """This process's two worker threads for capture_frame's independent stages (created on first use)."""
    if not _WORKER:
        _WORKER.append(concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="mreg-capture"))
    return _WORKER[0]


def _colour_view_then_shade(rc, cam, T_world_cam, shade_seed, adaptive, colour=None, nthreads=0, view=None):
    """(render_view dict of the colour camera, a future of its shaded RGB (H, W, 3) uint8).

    ``colour``: the bench's SessionColour (None: today's ``shade_rgb``, COLOUR_FIELDS). The
    shading is queued on the worker threads, so that the re-sampling can use the colour view
    while it runs. ``view``: the colour view already rendered (with ``render_fields(colour)``);
    ``rc`` is then only the shadow rays' scene.
    """
    cv = view if view is not None else render_view(rc, cam.K_colour, T_world_cam, cam.colour.width, cam.colour.height,
                                                   fields=render_fields(colour), adaptive=adaptive, nthreads=nthreads)
    if colour is None:
        return cv, _worker().submit(shade_rgb, cv, T_world_cam, seed=shade_seed)
    return cv, _worker().submit(shade_session, cv, T_world_cam, colour, raycaster=rc, frame_seed=shade_seed)


def _wait_all(jobs):
    """Wait for futures and for the shading future a finished colour job returned (no worker outlives a frame)."""
    concurrent.futures.wait(jobs)
    inner = [j.result()[1] for j in jobs[:1] if j.exception() is None]
    concurrent.futures.wait(inner)


_COLOUR_PROCESSES = weakref.WeakKeyDictionary()  # bench -> its ColourProcess ("process" benches)


def _colour_process(bench):
    """The bench's colour child process (started on first use, stopped with the bench or at exit)."""
    from mreg.sim.colour_process import ColourProcess

    cp = _COLOUR_PROCESSES.get(bench)
    if cp is None:
        cp = ColourProcess(bench.parts, bench.cam.colour.width, bench.cam.colour.height)
        _COLOUR_PROCESSES[bench] = cp
        if len(_COLOUR_PROCESSES) == 1:
            atexit.register(_close_colour_processes)
    return cp


def _close_colour_processes():
    for cp in list(_COLOUR_PROCESSES.values()):
        cp.close()
    _COLOUR_PROCESSES.clear()


def _depth_branch(bench, rc, T_world_cam, timestamp_s, rng, nthreads=0, occlusion_thread=True, view=None):
    """The depth imager's view, its D415 measurement and validity (stereo occlusion included).

    The occlusion queries (ray casts for ``occlusion_candidates`` only) run on a worker thread
    while this thread applies the D415 model (``occlusion_thread=False``: here, first);
    ``nthreads`` Embree threads per cast (0: all cores); ``view``: the depth view already rendered.
    Returns (depth view, depth_meas, valid_d).
    """
    cam = bench.cam
    T_world_depth = T_world_cam @ cam.T_colour_depth
    dv = view if view is not None else render_view(rc, cam.K_depth, T_world_depth, cam.depth.width, cam.depth.height,
                                                   fields=DEPTH_FIELDS, adaptive=bench.adaptive_cast, nthreads=nthreads)
    if occlusion_thread:
        job = _worker().submit(occlusion_mask, rc, T_world_depth, dv["depth_mm"], cam, nthreads=nthreads)
    else:
        occluded = occlusion_mask(rc, T_world_depth, dv["depth_mm"], cam, nthreads=nthreads)
    try:
        depth_meas, valid_d = _measure_depth(bench, dv, rng, timestamp_s)
    finally:  # never leave the worker running past this frame
        if occlusion_thread:
            concurrent.futures.wait([job])
    if occlusion_thread:
        occluded = job.result()
    valid_d &= ~occluded
    return dv, np.where(valid_d, depth_meas, np.float32(0.0)), valid_d


def _measure_depth(bench, dv, rng, timestamp_s):
    """The D415 model on the depth imager's view (noise and invalid pixels but the stereo occlusion)."""
    return d415.capture_depth(dv["depth_mm"], dv["normal_cam"], dv["material"], bench.cam, None, rng, bench.noise_cfg,
                                 light_pos_cam=LIGHT_POS_DEPTH_MM, time_s=float(timestamp_s), unit=bench.device)


def _reported_cam(bench):
    """The camera with the bench unit's reported depth-to-colour extrinsics, or None (no error, or noise off)."""
    if bench.noise_cfg.enabled and d415_device.has_extrinsic_error(bench.device):
        return d415_device.reported_cam(bench.cam, bench.device)
    return None


def _colour_point_map(bench, cv, dv, depth_meas, valid_d):
    """(xyz (H, W, 3) colour frame, valid) of the depth aligned to colour, with the unit's reported extrinsics.

    The rgb and label stay the true colour camera's (``cv``); the depth lands where the reported
    extrinsics put it (the "resample" alignment fills the rays of the colour camera where the
    reported extrinsics place it, ``d415_device.moved_view`` of ``cv``), so colour and depth edges
    are offset by the calibration error.
    """
    cam_rep = _reported_cam(bench)
    cam = cam_rep or bench.cam
    if bench.align == "rs_align":
        aligned, valid = d415.align_depth_to_colour(depth_meas, cam)
        return d415.colour_point_map(aligned, cam), valid
    if cam_rep is not None:  # T_colour_reportedColour = T_colour_depth @ T_depth_reportedColour
        cv = d415_device.moved_view(cv, cam.K_colour, bench.cam.T_colour_depth @ cam_rep.T_depth_colour)
    return _resample_to_colour(cv, dv["depth_mm"], depth_meas, valid_d, cam)


def capture_frame(bench, T_world_cam, T_world_femur, *, timestamp_s=0.0, rng, raycaster=None,
                  T_world_femur_tracker=None, shade_seed=0, motion=None):
    """Render one frame record (dict, data_specs/frame_record.md) of the bench.

    ``T_world_cam`` pose of the colour camera (the frame's camera); ``T_world_femur`` the
    femur's true pose; ``T_world_femur_tracker`` the femur pose at the tracker's sampling
    time (defaults to T_world_femur: synchronised clocks). ``raycaster``: the bench's scene
    posed (``raycaster_for``; a "process" bench's colour child renders ``bench.parts`` with
    the raycaster's pose). ``motion``: a ``motion_effects.FrameMotion``; the frame is then
    captured during it (rolling shutter, exposure blur, depth-colour offset, the leg posed by
    groups, as ``bench.motion_effects`` sets), its poses are ``motion.pose_at(timestamp_s)``
    (pass None for T_world_cam and T_world_femur) and ``raycaster`` is not used.
    """
    if motion is not None:
        if T_world_cam is not None or T_world_femur is not None:
            raise ValueError("capture_frame: with motion, the poses come from motion.pose_at (pass None, None)")
        return capture_moving_frame(bench, motion, timestamp_s=timestamp_s, rng=rng,
                                    T_world_femur_tracker=T_world_femur_tracker, shade_seed=shade_seed)
    cam = bench.cam
    T_world_cam = np.asarray(T_world_cam, np.float64)
    T_world_femur = np.asarray(T_world_femur, np.float64)
    rc = raycaster if raycaster is not None else raycaster_for(bench, T_world_femur)
    # The colour camera's branch (render, then shade) runs beside the depth imager's (render,
    # D415 model with the occlusion queries on a worker thread), on a worker thread or, for a
    # "process" bench, in a child process (colour_process.py: threads share the interpreter
    # lock). Results do not depend on which or on the timing (each stage is deterministic;
    # only the depth branch draws from ``rng``). Every cast may use all cores (Embree's default).
    if bench.colour_worker == "process":
        # one core per branch: one Embree thread per cast and no worker thread here (measured on
        # the 2-core machine, same runs: 0.25-0.28 s per 1280x720 frame, against 0.29-0.30 s with
        # all cores per cast)
        cp = _colour_process(bench)
        cp.submit(rc.T_world_scene, cam.K_colour, T_world_cam, int(shade_seed), bench.adaptive_cast, nthreads=1,
                  colour=bench.colour)
        try:
            dv, depth_meas, valid_d = _depth_branch(bench, rc, T_world_cam, timestamp_s, rng, nthreads=1,
                                                    occlusion_thread=False)
        finally:  # collect the child's answer even on an error here (keeps the pipe in step)
            cv = cp.result()
        rgb = cv["rgb"]
        xyz, valid = _colour_point_map(bench, cv, dv, depth_meas, valid_d)
    else:
        jobs = [_worker().submit(_colour_view_then_shade, rc, cam, T_world_cam, int(shade_seed), bench.adaptive_cast,
                                 bench.colour)]
        try:
            dv, depth_meas, valid_d = _depth_branch(bench, rc, T_world_cam, timestamp_s, rng)
            cv, shade_job = jobs[0].result()
            xyz, valid = _colour_point_map(bench, cv, dv, depth_meas, valid_d)
        finally:  # never leave a worker running past this frame (e.g. on an error here)
            _wait_all(jobs)
        rgb = shade_job.result()
    T_tc, T_tf = _measure_markers(bench, T_world_cam, T_world_femur if T_world_femur_tracker is None else T_world_femur_tracker, rng)
    return _frame_record(bench, T_world_cam, T_world_femur, timestamp_s, rgb, xyz, valid, cv["label"], T_tc, T_tf)


def _frame_record(bench, T_world_cam, T_world_femur, timestamp_s, rgb, xyz, valid, label, T_tc, T_tf):
    cam, knee = bench.cam, bench.knee
    T_cam_world = np.linalg.inv(T_world_cam)
    return {
        "rgb": rgb,
        "xyz": xyz,
        "valid": valid,
        "label": label.astype(np.uint8),
        "K": cam.K_colour.astype(np.float64),
        "T_cam_femur": T_cam_world @ T_world_femur,
        "timestamp_s": np.float64(timestamp_s),
        "T_tracker_camMarker": T_tc,
        "T_tracker_femurMarker": T_tf,
        "T_cam_tibia": T_cam_world @ T_world_femur @ knee.T_femur_bone["tibia"],
        "T_cam_patella": T_cam_world @ T_world_femur @ knee.T_femur_bone["patella"],
        "depth_unit_mm": np.float64(cam.depth_unit_mm),
        "capture_session": np.int64(bench.session),
        "flexion_deg": np.float64(knee.flexion_deg),
        "exposure": np.float64(bench.exposure),
        "side": np.array(knee.side),
        "femur_mesh": np.array(knee.femur_source.path),
        "femur_sha256": np.array(knee.femur_source.sha256),
        "femur_instance": np.array(knee.femur_source.instance),
    }



def _still(motion, t, times):
    """True when the poses at every one of ``times`` are those at t (nothing moves during the frame)."""
    ref = motion.pose_at(t)
    for s in times:
        p = motion.pose_at(s)
        if not (np.array_equal(p[0], ref[0]) and np.array_equal(p[1], ref[1]) and float(p[2]) == float(ref[2])):
            return False
    return True


def _with_flexion(record, rig, T_world_cam, T_world_femur, flexion_deg):
    """The record's tibia / patella poses and flexion at the frame's flexion."""
    if float(flexion_deg) == rig.flexion0_deg:
        return record
    T_fb = rig.T_femur_bone(flexion_deg)
    T_cam_world = np.linalg.inv(np.asarray(T_world_cam, np.float64))  # as _frame_record
    record["T_cam_tibia"] = T_cam_world @ np.asarray(T_world_femur, np.float64) @ T_fb["tibia"]
    record["T_cam_patella"] = T_cam_world @ np.asarray(T_world_femur, np.float64) @ T_fb["patella"]
    record["flexion_deg"] = np.float64(flexion_deg)
    return record


def capture_moving_frame(bench, motion, *, timestamp_s, rng, T_world_femur_tracker=None, shade_seed=0):
    """``capture_frame``'s record of a frame captured during ``motion`` (see mreg.sim.motion_effects).

    With the bench's motion effects off, or nothing moving during the frame, the frame is
    rendered at one instant (``capture_frame`` with the scene posed at ``timestamp_s``; bit-identical
    to it when one pose places every part).
    """
    if not isinstance(motion, motion_effects.FrameMotion):
        raise motion_effects.MotionEffectsError(f"motion must be a FrameMotion, got {type(motion).__name__}")
    me = bench.motion_effects if bench.motion_effects is not None else motion_effects.MotionEffects()
    t = float(timestamp_s)
    T_wc, T_wf, flex = motion.pose_at(t)
    T_wc, T_wf = np.asarray(T_wc, np.float64), np.asarray(T_wf, np.float64)
    rig = motion_effects.leg_rig(bench)
    cam = bench.cam
    Hc, Wc, Hd, Wd = cam.colour.height, cam.colour.width, cam.depth.height, cam.depth.width
    t_depth = t + me.depth_colour_offset_s
    span = [t + s * (me.colour_readout_s / 2 + me.colour_exposure_s / 2) for s in (-1, 1)]
    span += [t_depth + s * (me.depth_readout_s / 2 + me.depth_exposure_s / 2) for s in (-1, 1)] + [t_depth]
    if not me.enabled or _still(motion, t, span):
        rc = motion_effects.raycaster_at(bench, motion, t)
        if isinstance(rc, GroupedRaycaster) and bench.colour_worker == "process":
            raise motion_effects.MotionEffectsError("a leg posed by groups needs camera.colour_worker = 'thread'")
        rec = capture_frame(bench, T_wc, T_wf, timestamp_s=t, rng=rng, raycaster=rc,
                            T_world_femur_tracker=T_world_femur_tracker, shade_seed=shade_seed)
        return _with_flexion(rec, rig, T_wc, T_wf, flex)
    grc = rig.raycaster(flex)
    bands = me.bands
    col_times = lambda rows: motion_effects.row_times(t, me.colour_readout_s, Hc, rows)
    dep_times = lambda rows: motion_effects.row_times(t_depth, me.depth_readout_s, Hd, rows)
    # colour rows mapped to the depth rows that see the same elevation (the imagers are side by side)
    yn_c = camera_grid(cam.K_colour, 1, Hc)[1]
    colour_row_in_depth = lambda rows: dep_times(cam.K_depth[1, 1] * np.interp(rows, np.arange(Hc), yn_c) + cam.K_depth[1, 2])
    eye = np.eye(4)
    colour_fields = tuple(render_fields(bench.colour)) + ("geometry_id",)

    def colour_branch():
        """The colour view, its geometry at the depth rows' times (where the point map's surface lies), the shading job, the smear."""
        cv = motion_effects.render_rolling(rig, grc, motion, col_times, cam.K_colour, eye, Wc, Hc, colour_fields, bands,
                                           bench.adaptive_cast)
        shadow_rc = rig.posed(grc, T_wf, motion)  # the scene at the frame's time casts the shadows
        jobs = [_colour_view_then_shade(shadow_rc, cam, T_wc, int(shade_seed), bench.adaptive_cast,
                                        colour=bench.colour, view=v)[1]
                for v in [cv] + [w for w in [motion_effects.world_texture_view(rig, grc, motion, cv)] if w is not None]]
        cvd = {"hit": cv["hit"], "depth_mm": motion_effects.depth_along_rays_at(rig, grc, motion, cv, colour_row_in_depth)}
        return cv, cvd, jobs, motion_effects.smear_px(rig, grc, motion, cv, eye, me.colour_exposure_s)

    # the colour branch on a worker thread beside the depth branch, as capture_frame's
    jobs = [_worker().submit(colour_branch)]
    try:
        dv = motion_effects.render_rolling(rig, grc, motion, dep_times, cam.K_depth, cam.T_colour_depth, Wd, Hd,
                            tuple(DEPTH_FIELDS) + ("geometry_id",), bands, bench.adaptive_cast)
        T_wc_depth, T_wf_depth, _ = motion.pose_at(t_depth)
        dv_m, depth_meas, valid_d = _depth_branch(bench, rig.posed(grc, T_wf_depth, motion), T_wc_depth, t_depth,
                                                  rng, view=dv)
        if me.depth_exposure_s > 0:
            su_d, sv_d = motion_effects.smear_px(rig, grc, motion, dv, cam.T_colour_depth, me.depth_exposure_s)
            valid_d = valid_d & ~motion_effects.smear_edge_mask(dv["depth_mm"], su_d, sv_d, me.blur_samples_max,
                                                                me.depth_smear_edge_mm)
            depth_meas = np.where(valid_d, depth_meas, np.float32(0.0))
        cv, cvd, shade_jobs, (su, sv) = jobs[0].result()
        xyz, valid = _colour_point_map(bench, cvd, dv_m, depth_meas, valid_d)
    finally:  # never leave a worker running past this frame (the colour branch, then its shading)
        concurrent.futures.wait(jobs)
        if jobs[0].exception() is None:
            concurrent.futures.wait(jobs[0].result()[2])
    rgb = shade_jobs[0].result()
    if len(shade_jobs) > 1:  # the world-fixed parts shaded in their own frame (their texture stays put)
        world = (np.take(grc.geometry_group, cv["geometry_id"], mode="clip") == grc.group_names.index("world")) & cv["hit"]
        rgb = np.where(world[..., None], shade_jobs[1].result(), rgb)
    rgb = motion_effects.blur_along(rgb, su, sv, me.blur_samples_max)
    T_tc, T_tf = _measure_markers(bench, T_wc, T_wf if T_world_femur_tracker is None else T_world_femur_tracker, rng)
    rec = _frame_record(bench, T_wc, T_wf, t, rgb, xyz, valid, cv["label"], T_tc, T_tf)
    return _with_flexion(rec, rig, T_wc, T_wf, flex)


def capture_burst(bench, T_world_cam, T_world_femur, n_frames, *, timestamp_s=0.0, frame_interval_s=1.0 / 30.0, rng,
                  raycaster=None, T_world_femur_tracker=None, shade_seed=0):
    """``n_frames`` frame records of a camera and knee held still (the static protocol's frames at one pose).

    The scene is rendered once (both views, the stereo occlusion and the colour image, which
    all frames share); each frame draws its own D415 measurement (depth noise, invalid and
    flying pixels; the bias field at its timestamp, ``timestamp_s + j * frame_interval_s``) and
    its own tracker readings, from ``rng`` in frame order, so the first frame is
    ``capture_frame``'s with the same arguments. Arguments as ``capture_frame``.
    """
    n_frames = int(n_frames)
    if n_frames < 1:
        raise ValueError(f"capture_burst needs n_frames >= 1, got {n_frames}")
    cam = bench.cam
    T_world_cam = np.asarray(T_world_cam, np.float64)
    T_world_femur = np.asarray(T_world_femur, np.float64)
    rc = raycaster if raycaster is not None else raycaster_for(bench, T_world_femur)
    T_world_depth = T_world_cam @ cam.T_colour_depth
    jobs = [_worker().submit(_colour_view_then_shade, rc, cam, T_world_cam, int(shade_seed), bench.adaptive_cast,
                             bench.colour)]
    try:
        dv = render_view(rc, cam.K_depth, T_world_depth, cam.depth.width, cam.depth.height, fields=DEPTH_FIELDS,
                         adaptive=bench.adaptive_cast)
        occluded = occlusion_mask(rc, T_world_depth, dv["depth_mm"], cam)
        cv, shade_job = jobs[0].result()
    finally:  # never leave a worker running past this call
        _wait_all(jobs)
    rgb = shade_job.result()
    T_wf_tracker = T_world_femur if T_world_femur_tracker is None else T_world_femur_tracker
    frames = []
    for j in range(n_frames):
        t = float(timestamp_s) + j * float(frame_interval_s)
        depth_meas, valid_d = _measure_depth(bench, dv, rng, t)
        valid_d &= ~occluded
        xyz, valid = _colour_point_map(bench, cv, dv, np.where(valid_d, depth_meas, np.float32(0.0)), valid_d)
        T_tc, T_tf = _measure_markers(bench, T_world_cam, T_wf_tracker, rng)
        frames.append(_frame_record(bench, T_world_cam, T_world_femur, t, rgb, xyz, valid, cv["label"], T_tc, T_tf))
    return frames
