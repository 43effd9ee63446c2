"""`mreg make-dataset`: simulate capture sessions, label them automatically, store shards.

Each capture session (one bench set-up: knee flexion, incision size, hand-eye
calibration, probe scan) is one unit of work and one shard; a finished session
leaves DIR/shards/shard_NNNNN.npz and DIR/shards/session_NNNNN.json. A rerun skips
finished sessions, so an interrupted run resumes without lost or duplicated
samples (every session is seeded by its index alone). Sessions run in this process, on
local worker processes or as Ray tasks (``executor``, see ``mreg.data.executors``).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

from mreg.data import dataset
from mreg.data.executors import check_executor, run_sessions
from mreg.data.labelling import LabellingError, auto_label, averaged_frame, label_kwargs, mask_iou
from mreg.io.frames import LABELS, FrameError, validate_frame


def session_plan(cfg, session):
    """Knee flexion (deg) and exposure of a session, drawn from its seed."""
    rng = np.random.default_rng([int(cfg.seed), session, 101])
    return float(rng.uniform(*cfg.flexion_range_deg)), float(rng.uniform(*cfg.exposure_range))


def session_views(cfg, session):
    """(bench, camera poses) of a dataset session: its set-up and its static-protocol views (femur frame = world)."""
    from mreg.sim import capture, motion
    from mreg.sim.leg import leg_axes
    from mreg.sim.view import view_kwargs

    flexion, exposure = session_plan(cfg, session)
    bench = capture.make_bench(cfg, session, flexion_deg=flexion, exposure=exposure)
    fr = bench.knee.femur_frame
    axes = leg_axes(bench.knee)
    rng = np.random.default_rng([int(cfg.seed), session, 11])
    poses = motion.static_protocol(int(cfg.poses_per_session), 1, fr.distal_centre, rng=rng,
                                   distance_range_mm=tuple(cfg.distance_mm), cone_deg=float(cfg.cone_deg),
                                   up_world=axes.up, image_up_world=axes.thigh_up, **view_kwargs(cfg, bench))
    return bench, poses


def capture_to_record(frame, P_femurMarker, T_camMarker_cam, cfg, label_frame=None):
    """Label a frame record and cut its 160x160 ROI. Returns (record, None) or (None, skip reason).

    ``label_frame``: the record the labeller runs on (``labelling.averaged_frame`` of a still
    burst whose first frame is ``frame``); the sample keeps ``frame``'s own point map.
    """
    try:
        validate_frame(frame)
    except FrameError:
        return None, "corrupt_frame"
    if not frame["valid"].any():
        return None, "no_valid_depth"
    lab = cfg.labelling
    try:
        res = auto_label(frame if label_frame is None else label_frame, P_femurMarker, T_camMarker_cam,
                         **label_kwargs(lab))
    except LabellingError as e:
        return None, e.reason
    mask = res.mask & frame["valid"]  # a label is a valid pixel of the sample's own frame
    if not mask.any():
        return None, "empty_label"
    rows, cols = np.nonzero(mask)
    centre = np.array([rows.mean(), cols.mean()], np.float32)
    auto = mask.astype(np.uint8)
    xyz, valid, label, gt, origin = dataset.crop_capture(frame["xyz"], frame["valid"], auto, frame["label"], centre)
    if valid.mean() < float(lab.min_valid_fraction):
        return None, "no_valid_depth_in_roi"
    if label.sum() == 0:
        return None, "empty_label"
    record = dict(
        xyz=dataset.encode_xyz(xyz, valid), valid=valid, label=label, gt_label=gt, crop_origin=origin, centre_rc=centre,
        rgb=frame["rgb"], K=frame["K"], T_cam_femur=frame["T_cam_femur"],
        session=int(frame.get("capture_session", 0)), camera_pose_id=int(frame.get("camera_pose_id", 0)),
        auto_label_iou=mask_iou(mask, frame["label"] == LABELS["femur"], frame["valid"]),
    )
    return record, None


def simulate_session(cfg_json, session):
    """Worker: simulate and label one session; returns (records, stats). Writes nothing."""
    import ml_collections

    from mreg.sim import capture

    cfg = ml_collections.ConfigDict(json.loads(cfg_json))
    bench, poses = session_views(cfg, session)
    flexion, exposure = bench.knee.flexion_deg, bench.exposure
    rc = capture.raycaster_for(bench, np.eye(4))
    records, skipped = [], Counter()
    min_fraction = float(cfg.labelling.average_min_fraction)  # of a burst's frames, for its mean point map
    for i, p in enumerate(poses):
        # the camera held still for labelling.average_frames frames; the sample is the first
        frames = capture.capture_burst(bench, p["T_world_cam"], np.eye(4), int(cfg.labelling.average_frames),
                                       timestamp_s=p["timestamp_s"], rng=np.random.default_rng([int(cfg.seed), session, i, 3]),
                                       raycaster=rc, shade_seed=session * 1000 + i)
        frame = frames[0]
        frame["camera_pose_id"] = np.int64(p["camera_pose_id"])
        rec, why = capture_to_record(frame, bench.probe_points_femurMarker, bench.T_camMarker_cam_calibrated, cfg,
                                     label_frame=averaged_frame(frames, min_fraction))
        if rec is None:
            skipped[why] += 1
        else:
            records.append(rec)
    src = bench.knee.femur_source
    stats = {"session": session, "n_captures": len(records), "skipped": dict(skipped), "flexion_deg": flexion,
             "exposure": exposure, "femur_mesh": src.path, "femur_sha256": src.sha256, "femur_instance": src.instance,
             "auto_label_iou": [float(r["auto_label_iou"]) for r in records]}
    return records, stats


def store_session(out_dir, records, stats):
    """Write a simulated session's shard, then its done-marker; returns the stats with the shard's name."""
    out_dir = Path(out_dir)
    session = int(stats["session"])
    shard = out_dir / "shards" / f"shard_{session:05d}.npz"
    if records:
        dataset.write_shard(shard, records)
    stats = dict(stats, shard=shard.name if records else None)
    tmp = out_dir / "shards" / f"session_{session:05d}.json.tmp"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text(json.dumps(stats))
    tmp.replace(out_dir / "shards" / f"session_{session:05d}.json")  # the done-marker, written last
    return stats


def run(cfg, out_dir, args=None):
    """The `mreg make-dataset` command."""
    from tqdm import tqdm

    from mreg.config import to_dict
    from mreg.sim.anatomy import resolve_anatomy_config

    resolve_anatomy_config(cfg.anatomy)  # the config the run writes names the folder and femur it used
    out_dir = Path(out_dir)
    (out_dir / "shards").mkdir(parents=True, exist_ok=True)
    cfg_json = json.dumps(to_dict(cfg), sort_keys=True)
    t0 = time.perf_counter()
    todo, done = [], {}
    for s in range(int(cfg.n_sessions)):
        marker = out_dir / "shards" / f"session_{s:05d}.json"
        try:
            done[s] = json.loads(marker.read_text())
            if done[s]["shard"] is not None:
                dataset.read_shard(out_dir / "shards" / done[s]["shard"])  # a corrupt shard is redone
        except (OSError, ValueError, dataset.DatasetError):
            done.pop(s, None)
            todo.append(s)
    resumed = len(done)
    executor = check_executor(str(cfg.executor))
    with tqdm(total=int(cfg.n_sessions), initial=resumed, desc="make-dataset", unit="session") as bar:
        def store(result):
            st = store_session(out_dir, *result)
            done[st["session"]] = st
            bar.update(1)

        run_sessions(simulate_session, store, [(cfg_json, s) for s in todo], executor=executor,
                     workers=int(cfg.workers))
    sessions = [done[s] for s in sorted(done)]
    shards = [st["shard"] for st in sessions if st["shard"]]
    n_captures = sum(st["n_captures"] for st in sessions)
    skipped = Counter()
    for st in sessions:
        skipped.update(st["skipped"])
    ious = np.array([v for st in sessions for v in st["auto_label_iou"]])
    if n_captures == 0:
        raise dataset.DatasetError("no capture could be labelled; see the skipped counts in the session files")
    index = {"shards": shards, "n_captures": n_captures, "seed": int(cfg.seed),
             "image_size": [int(cfg.camera.width), int(cfg.camera.height)], "format_version": 1}
    (out_dir / "index.json").write_text(json.dumps(index, indent=2))
    if skipped:
        print(f"make-dataset: warning: skipped {sum(skipped.values())} captures: {dict(skipped)}")
    return {
        "n_captures": n_captures,
        "n_sessions": len(sessions),
        "auto_label_iou_mean": float(ious.mean()),
        "auto_label_iou_sd": float(ious.std(ddof=1)) if len(ious) > 1 else 0.0,
        "auto_label_iou_min": float(ious.min()),
        "skipped": {"total": int(sum(skipped.values())), **{k: int(v) for k, v in skipped.items()}},
        "resumed_sessions": resumed,
        "executor": executor,
        "seconds": time.perf_counter() - t0,
        "dataset_dir": str(out_dir),
    }
