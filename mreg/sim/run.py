"""`mreg simulate`: render frame records of the static or hand-held protocol.

Writes DIR/frames/NNNNNN.npz (data_specs/frame_record.md), DIR/session.npz (what the
bench knows: probe points, calibrated hand-eye transform), PNG previews and the
results.json figures (n_frames, seconds_per_frame).
"""

from __future__ import annotations

import json
import os
import time
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from mreg.geometry.se3_np import look_at
from mreg.io.frames import save_frame


# worker processes are spawned, not forked: the parent may already run JAX threads
_SPAWN = multiprocessing.get_context("spawn")


def protocol_frames(bench, cfg):
    """List of per-frame specs: dict(T_world_cam, T_world_femur, T_world_femur_tracker, timestamp_s, ids, motion).

    ``motion``: None (static protocol) or the hand-held protocol's ``motion_effects.FrameMotion``
    (the frame is captured during it).
    """
    from mreg.sim import anatomy, motion, motion_effects
    from mreg.sim.leg import leg_axes
    from mreg.sim.view import view_kwargs

    knee = bench.knee
    fr = knee.femur_frame
    axes = leg_axes(knee)
    rng = np.random.default_rng([int(cfg.seed), bench.session, 11])
    if cfg.protocol == "static":
        s = cfg.static
        poses = motion.static_protocol(int(s.n_poses), int(s.frames_per_pose), fr.distal_centre, rng=rng,
                                       distance_range_mm=tuple(s.distance_mm), cone_deg=float(s.cone_deg),
                                       up_world=axes.up, image_up_world=axes.thigh_up, **view_kwargs(cfg, bench))
        return [dict(T_world_cam=p["T_world_cam"], T_world_femur=np.eye(4), T_world_femur_tracker=None,
                     timestamp_s=p["timestamp_s"], camera_pose_id=p["camera_pose_id"], frame_in_pose=p["frame_in_pose"],
                     motion=None)
                for p in poses]
    if cfg.protocol == "hand_held":
        h = cfg.hand_held
        # The world frame is the femur's on the table (where the scene was built); the leg starts
        # lifted about the hip by lift_deg (the knee away from the table) and moves from there.
        T0 = np.eye(4)
        if float(h.lift_deg) != 0.0:
            sign = 1.0 if np.cross(axes.lateral, fr.distal_centre - fr.head_centre) @ axes.up > 0 else -1.0
            T0 = motion.lift_about_hip(fr.head_centre, sign * axes.lateral, float(h.lift_deg))
        lo, hi = anatomy.FLEXION_RANGE_DEG
        amp = float(h.flexion_amplitude_deg)
        if amp < 0:
            raise ValueError(f"hand_held.flexion_amplitude_deg must be >= 0, got {amp}")
        flex_range = (max(lo, knee.flexion_deg - amp), min(hi, knee.flexion_deg + amp))
        traj = motion.hand_held_motion(fr.head_centre, T0, distal_centre_femur=fr.distal_centre,
                                       duration_s=float(h.duration_s), fps=float(h.fps), amplitude_deg=tuple(h.amplitude_deg),
                                       frequency_range_hz=tuple(h.frequency_range_hz), max_speed_mm_s=float(h.max_speed_mm_s),
                                       flexion_range_deg=flex_range,
                                       flexion_frequency_range_hz=tuple(h.flexion_frequency_range_hz),
                                       tracker_time_offset_s=float(h.tracker_time_offset_s), seed=motion_seed(cfg))
        distal0 = T0[:3, :3] @ fr.distal_centre + T0[:3, 3]
        eye = distal0 + float(h.camera_distance_mm) * (T0[:3, :3] @ axes.up)
        T_world_cam = look_at(eye, distal0, T0[:3, :3] @ axes.thigh_up)
        frame_motion = motion_effects.FrameMotion(motion.StillCameraLegPoses(traj["leg_motion"], T_world_cam, traj),
                                                  leg_only=bool(h.leg_only))
        return [dict(T_world_cam=T_world_cam, T_world_femur=traj["T_world_femur"][i],
                     T_world_femur_tracker=traj["T_world_femur_tracker"][i], timestamp_s=float(traj["timestamps_s"][i]),
                     camera_pose_id=0, frame_in_pose=i, motion=frame_motion) for i in range(len(traj["timestamps_s"]))]
    raise ValueError(f"protocol must be 'static' or 'hand_held', got {cfg.protocol!r}")


def motion_seed(cfg):
    """The seed of the hand-held motion's random draw: ``hand_held.motion_seed``, or the bench's ``seed``
    where that is -1 (so that several motions can be recorded on one bench)."""
    seed = int(cfg.hand_held.motion_seed)
    if seed < -1:
        raise ValueError(f"hand_held.motion_seed must be >= 0 or -1 (the bench's seed), got {seed}")
    return int(cfg.seed) if seed == -1 else seed


_BENCH = {}


def _bench(cfg_json, session):
    import ml_collections

    from mreg.sim.capture import make_bench

    key = (cfg_json, session)
    if key not in _BENCH:
        _BENCH.clear()
        _BENCH[key] = make_bench(ml_collections.ConfigDict(json.loads(cfg_json)), session)
    return _BENCH[key]


def render_spec(cfg_json, session, i, spec, rc_cache):
    """Frame record ``i`` of a protocol (a ``protocol_frames`` spec), rendered with this process's
    cached bench; ``rc_cache`` (a dict the caller keeps) holds the posed raycaster, re-posed when
    the leg moved. Deterministic in (config, session, i)."""
    import ml_collections

    from mreg.sim.capture import capture_frame, raycaster_for

    cfg = ml_collections.ConfigDict(json.loads(cfg_json))
    bench = _bench(cfg_json, session)
    rng = np.random.default_rng([int(cfg.seed), session, i])
    if spec.get("motion") is not None:
        frame = capture_frame(bench, None, None, timestamp_s=spec["timestamp_s"], rng=rng, motion=spec["motion"],
                              T_world_femur_tracker=spec["T_world_femur_tracker"], shade_seed=i)
        frame["camera_pose_id"] = np.int64(spec["camera_pose_id"])
        frame["frame_in_pose"] = np.int64(spec["frame_in_pose"])
        return frame
    T_wf = np.asarray(spec["T_world_femur"])
    rc, rc_pose = rc_cache.get("rc", (None, None))
    if rc is None:
        rc = raycaster_for(bench, T_wf)
    elif not np.array_equal(rc_pose, T_wf):  # the leg moved: re-pose, no rebuild
        rc = rc.posed(T_wf)
    rc_cache["rc"] = (rc, T_wf)
    frame = capture_frame(bench, spec["T_world_cam"], T_wf, timestamp_s=spec["timestamp_s"], rng=rng,
                          raycaster=rc, T_world_femur_tracker=spec["T_world_femur_tracker"], shade_seed=i)
    frame["camera_pose_id"] = np.int64(spec["camera_pose_id"])
    frame["frame_in_pose"] = np.int64(spec["frame_in_pose"])
    return frame


def _render_chunk(cfg_json, session, specs, out_dir, previews):
    """Worker: render and save a list of (index, spec); returns seconds per frame list."""
    times, rc_cache = [], {}
    for i, spec in specs:
        t0 = time.perf_counter()
        frame = render_spec(cfg_json, session, i, spec, rc_cache)
        save_frame(Path(out_dir) / "frames" / f"{i:06d}.npz", frame)
        times.append(time.perf_counter() - t0)
        if previews:
            write_previews(frame, Path(out_dir) / "previews" / f"{i:06d}")
    return times


def write_previews(frame, stem):
    """RGB, depth colour map and label overlay PNGs of a frame record."""
    import cv2

    stem.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(f"{stem}_rgb.png", frame["rgb"][..., ::-1])
    z = frame["xyz"][..., 2]
    v = frame["valid"]
    lo, hi = (np.percentile(z[v], [1, 99]) if v.any() else (0.0, 1.0))
    zn = np.clip((z - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    depth = cv2.applyColorMap(zn, cv2.COLORMAP_TURBO)
    depth[~v] = 0
    cv2.imwrite(f"{stem}_depth.png", depth)
    colours = np.array([[0, 0, 0], [255, 230, 0], [0, 160, 255], [255, 0, 200], [200, 80, 80], [160, 160, 160]], np.uint8)
    overlay = (0.5 * frame["rgb"] + 0.5 * colours[np.clip(frame["label"], 0, 5)]).astype(np.uint8)
    cv2.imwrite(f"{stem}_labels.png", overlay[..., ::-1])


def run(cfg, out_dir, args=None):
    """The `mreg simulate` command."""
    from tqdm import tqdm

    from mreg.config import to_dict
    from mreg.sim.anatomy import resolve_anatomy_config
    from mreg.sim.capture import make_bench

    resolve_anatomy_config(cfg.anatomy)  # the config the run writes names the folder and femur it used
    out_dir = Path(out_dir)
    (out_dir / "frames").mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    bench = make_bench(cfg, 0)
    _BENCH.clear()
    cfg_json = json.dumps(to_dict(cfg), sort_keys=True)
    _BENCH[(cfg_json, 0)] = bench
    np.savez(out_dir / "session.npz", probe_points_femurMarker=bench.probe_points_femurMarker,
             T_camMarker_cam_calibrated=bench.T_camMarker_cam_calibrated,
             T_camMarker_cam_true=bench.T_camMarker_cam, T_femurMarker_femur_true=bench.T_femurMarker_femur,
             T_world_tracker=bench.T_world_tracker, parametric=np.bool_(bench.knee.parametric),
             femur_mesh=np.array(bench.knee.femur_source.path), femur_sha256=np.array(bench.knee.femur_source.sha256),
             femur_instance=np.array(bench.knee.femur_source.instance))
    specs = list(enumerate(protocol_frames(bench, cfg)))
    workers = max(1, min(int(cfg.workers), os.cpu_count() or 1, len(specs)))
    times = []
    t_render = time.perf_counter()
    with tqdm(total=len(specs), desc="simulate", unit="frame") as bar:
        if workers == 1:
            for item in specs:
                times += _render_chunk(cfg_json, 0, [item], out_dir, cfg.previews)
                bar.update(1)
        else:
            # contiguous chunks keep each worker's leg pose steady (one raycaster per pose)
            chunks = [specs[k::workers] for k in range(workers)] if cfg.protocol == "static" else \
                [specs[k * len(specs) // workers:(k + 1) * len(specs) // workers] for k in range(workers)]
            small = [c[j:j + 4] for c in chunks for j in range(0, len(c), 4)]
            with ProcessPoolExecutor(workers, initializer=_worker_init, mp_context=_SPAWN) as ex:
                for t in ex.map(_render_chunk, [cfg_json] * len(small), [0] * len(small), small,
                                [str(out_dir)] * len(small), [cfg.previews] * len(small)):
                    times += t
                    bar.update(len(t))
    wall = time.perf_counter() - t_render
    return {
        "n_frames": len(specs),
        "seconds_per_frame": wall / max(len(specs), 1),
        "seconds_per_frame_single_process_median": float(np.median(times)) if times else None,
        "workers": workers,
        "image_size": [int(cfg.camera.width), int(cfg.camera.height)],
        "protocol": cfg.protocol,
        "parametric_bones": bool(bench.knee.parametric),
        "femur_instance": bench.knee.femur_source.instance,
        "bench_setup_s": t_render - t_start,
        "total_s": time.perf_counter() - t_start,
        "frames_dir": str(out_dir / "frames"),
    }


def _worker_init():
    os.environ.setdefault("OMP_NUM_THREADS", "1")
