"""``mreg track``: the pipeline on a frame source, with the I/O around it.

Three threads, so that no stage waits on another: a reader takes frames from the source (the
twin, a camera, a recording or a folder) and offers them at their timestamps' rate (``pace =
"real_time"``: the newest frame waits in a slot of one, an older one still waiting is dropped,
as a camera's queue does) or all of them (``"fast"``); the pipeline thread runs
``Pipeline.step``; a writer appends each estimate to ``DIR/poses.jsonl`` (flushed per frame,
so a crash loses nothing already written) and writes overlays. JAX releases the interpreter
lock while it computes, so the reader's decoding runs beside the networks.

Latency of a frame = the time from its arrival on the host (the reader has it) to its pose
being handed to the writer. The delivered pose is the estimate extrapolated over that latency
with the filter's velocity (``tracking.extrapolate``). Where the source has ground truth (the
twin), every delivered pose is compared with the truth at its delivery time on the camera's
clock (frame time + latency), interpolated between the frames, so latency counts.
"""

from __future__ import annotations

import itertools
import json
import queue
import threading
import time
from pathlib import Path

import numpy as np

from mreg.geometry import se3_np
from mreg.tracking.pipeline import ACQUIRE, LOST, Pipeline, TRACK, deliver

_END = object()


class TrackError(RuntimeError):
    """A tracking run that cannot start (source, models or femur model unusable)."""


def open_source(cfg, spec=None):
    """(source, sim_knee or None) for ``spec`` (default ``cfg.source``)."""
    spec = str(spec or cfg.source)
    if spec == "sim":
        from mreg.sim.stream import SimSource

        from mreg.tracking.setup import sim_config_for

        src = SimSource(sim_config_for(cfg), workers=int(cfg.sim.workers), n_frames=int(cfg.max_frames))
        return src, src.bench.knee
    from mreg.io.realsense import open_source as open_io

    return open_io(spec), None


class _Reader(threading.Thread):
    """Reads the source; offers frames paced (slot of one, newest wins) or all of them (bounded queue)."""

    def __init__(self, frames, pace, max_frames):
        super().__init__(name="mreg-reader", daemon=True)
        self.frames, self.pace, self.max_frames = frames, pace, int(max_frames)
        self.q = queue.Queue(maxsize=1 if pace == "real_time" else 4)
        self.truth = []  # (timestamp_s, T_cam_femur) of every frame read, dropped ones included
        self.dropped = 0
        self.error = None
        self.stop = threading.Event()

    def _offer(self, item):
        if self.pace == "real_time":
            while True:
                try:
                    self.q.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        self.q.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        pass
        while not self.stop.is_set():
            try:
                self.q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def run(self):
        t0 = ts0 = None
        n = 0
        try:
            for frame in self.frames:
                if self.stop.is_set():
                    break
                if frame.truth is not None and frame.truth.T_cam_femur is not None:
                    self.truth.append((frame.timestamp_s, np.asarray(frame.truth.T_cam_femur, np.float64)))
                if self.pace == "real_time":
                    if t0 is None:
                        t0, ts0 = time.perf_counter(), frame.timestamp_s
                    wait = t0 + (frame.timestamp_s - ts0) - time.perf_counter()
                    if wait > 0:
                        time.sleep(wait)
                self._offer((frame, time.perf_counter()))
                n += 1
                if self.max_frames and n >= self.max_frames:
                    break
        except Exception as e:  # a source that fails mid-stream (SourceError, camera unplugged): end cleanly
            self.error = f"{type(e).__name__}: {e}"
        finally:
            self._offer(_END)


class _Writer(threading.Thread):
    """Appends estimates to poses.jsonl (flushed per line) and writes overlays; never blocks the pipeline."""

    def __init__(self, out_dir, overlay_every, model, viewer=None):
        super().__init__(name="mreg-writer", daemon=True)
        self.q = queue.Queue()
        self.path = Path(out_dir) / "poses.jsonl"
        self.overlay_dir = Path(out_dir) / "overlays"
        self.overlay_every = int(overlay_every)
        self.model = model
        self.viewer = viewer

    def run(self):
        with open(self.path, "w") as f:
            while True:
                item = self.q.get()
                if item is _END:
                    return
                record, est, frame = item
                f.write(json.dumps(record) + "\n")
                f.flush()
                if self.overlay_every and est.index % self.overlay_every == 0:
                    from mreg.tracking.overlay import write_overlay

                    write_overlay(self.overlay_dir / f"{est.index:06d}.png", frame, est, self.model)
                if self.viewer is not None:
                    self.viewer.log(frame, est, record)


def truth_at(truth, t):
    """Ground-truth T_cam_femur at time t, interpolated on SE(3) between the frames around it (None
    outside their span by more than one frame interval)."""
    if not truth:
        return None
    ts = np.array([x[0] for x in truth])
    k = int(np.searchsorted(ts, t))
    if k == 0:
        return truth[0][1] if ts[0] - t < 0.05 else None
    if k >= len(ts):
        return truth[-1][1] if t - ts[-1] < 0.05 else None
    (t0, T0), (t1, T1) = truth[k - 1], truth[k]
    a = (t - t0) / max(t1 - t0, 1e-12)
    return se3_np.interpolate(T0, T1, a)


def track(cfg, out_dir, pipeline=None, source=None, progress=True):
    """Run the pipeline over a source; writes DIR/poses.jsonl and returns the results dict."""
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter()
    sim_knee = None
    if "sim" in cfg and "anatomy" in cfg.sim:
        from mreg.sim.anatomy import resolve_anatomy_config

        resolve_anatomy_config(cfg.sim.anatomy)  # the config the run writes names the folder and femur it used
    if source is None:
        source, sim_knee = open_source(cfg)
    if pipeline is None:
        from mreg.tracking.setup import load_model_for

        pipeline = Pipeline.build(cfg, load_model_for(cfg, sim_knee))
    frames = iter(source.frames())
    info = getattr(source, "info", {})
    if info.get("height") and info.get("width"):
        pipeline.warm_up((int(info["height"]), int(info["width"])))
    else:  # the size comes with the first frame
        first = next(frames, None)
        if first is not None:
            pipeline.warm_up(first.shape)
            frames = itertools.chain([first], frames)
    viewer = None
    if cfg.output.viewer == "rerun":
        from mreg.tracking.viewer import RerunViewer

        viewer = RerunViewer(out_dir / "track.rrd", pipeline.model)
    elif cfg.output.viewer != "none":
        raise TrackError(f"output.viewer must be 'none' or 'rerun', got {cfg.output.viewer!r}")
    reader = _Reader(frames, cfg.pace, cfg.max_frames)
    writer = _Writer(out_dir, cfg.output.overlay_every, pipeline.model, viewer)
    state = pipeline.init_state()
    rows = []
    setup_s = time.perf_counter() - t_setup
    writer.start()
    reader.start()
    t_first = None
    bar = tqdm(desc="track", unit="frame", disable=not progress)
    try:
        while True:
            item = reader.q.get()
            if item is _END:
                break
            frame, t_arrival = item
            t_first = t_first or t_arrival
            state, est = pipeline.step(state, frame)
            t_out = time.perf_counter()
            latency_s = t_out - t_arrival
            t_deliver = frame.timestamp_s + latency_s
            T_out = deliver(est, t_deliver, bool(cfg.tracking.extrapolate), float(cfg.tracking.max_extrapolate_s))
            record = est.summary()
            record.update(T_cam_femur_estimated=record["T_cam_femur"], T_cam_femur=None if T_out is None else T_out.tolist(),
                          t_deliver_s=t_deliver,
                          latency_ms=round(1e3 * latency_s, 3), device_id=frame.device_id)
            rows.append(record)
            writer.q.put((record, est, frame))
            bar.update(1)
            if len(rows) % 10 == 0:
                rate = len(rows) / max(t_out - t_first, 1e-9)
                bar.set_postfix_str(f"{rate:.1f} Hz {est.mode} {'ok' if est.accepted else '--'}")
    except KeyboardInterrupt:
        pass
    finally:
        reader.stop.set()
        writer.q.put(_END)
        writer.join()
        bar.close()
        source.close()
        if viewer is not None:
            viewer.close()
    wall = (time.perf_counter() - t_first) if t_first else 0.0
    results = summarise(rows, reader.truth, pipeline.model, wall)
    if reader.truth:  # the per-frame errors beside the poses
        with open(out_dir / "errors.jsonl", "w") as f:
            for r in rows:
                f.write(json.dumps({k: r[k] for k in ("index", "timestamp_s", "t_deliver_s", "mode", "accepted",
                                                      "error", "error_delivered")}) + "\n")
        results["errors_file"] = str(out_dir / "errors.jsonl")
    results.update(setup_s=round(setup_s, 2), source=dict(getattr(source, "info", {})), pace=cfg.pace,
                   frames_dropped_by_pacing=reader.dropped, source_error=reader.error,
                   poses=str(out_dir / "poses.jsonl"))
    return results


def _stats(x):
    x = np.asarray([v for v in x if v is not None], np.float64)
    if len(x) == 0:
        return None
    return {"mean": float(x.mean()), "sd": float(x.std()), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(x.max()), "n": int(len(x))}


def summarise(rows, truth, model, wall_s):
    """Throughput, latency, per-stage times, modes, flags and (with ground truth) errors of a run."""
    from mreg.geometry.pose_error import pose_errors

    n = len(rows)
    res = {"n_frames": n, "throughput_hz": n / wall_s if wall_s > 0 else None,
           "latency_ms": _stats([r["latency_ms"] for r in rows]),
           "stage_ms": {k: _stats([r["stage_ms"].get(k) for r in rows])
                        for k in ("localise", "segment", "register", "filter", "total")},
           "accepted": int(sum(r["accepted"] for r in rows)),
           "with_pose": int(sum(r["T_cam_femur"] is not None for r in rows)),
           "modes": {m: int(sum(r["mode"] == m for r in rows)) for m in (ACQUIRE, TRACK, LOST)}}
    flags = {}
    for r in rows:
        for f in r["flags"]:
            key = f.split(":")[0]
            flags[key] = flags.get(key, 0) + 1
    res["flags"] = flags
    reacq = [float(f.split(":")[1]) for r in rows for f in r["flags"] if f.startswith("reacquired_after_s:")]
    acq = [float(f.split(":")[1]) for r in rows for f in r["flags"] if f.startswith("acquired_after_s:")]
    res["acquire_s"] = acq[0] if acq else None
    res["reacquire_s_max"] = max(reacq) if reacq else 0.0
    res["lost_events"] = int(flags.get("lost", 0))
    if truth:
        # errors of the pose estimated for the frame's own time (the static figure) and of the pose as
        # delivered, against the truth at delivery time (the dynamic figure: latency counts)
        frame_errs, delivered_errs, false_acc = [], [], 0
        for r in rows:
            r["error"] = r["error_delivered"] = None
            T_frame = truth_at(truth, r["timestamp_s"])
            if r["T_cam_femur_estimated"] is not None and T_frame is not None:
                e = pose_errors(np.asarray(r["T_cam_femur_estimated"]), T_frame, model.frame)
                r["error"] = {k: float(v) for k, v in e.items()}
                frame_errs.append(r["error"])
                if r["accepted"] and (e["translation_mm"] > 5.0 or e["rotation_deg"] > 5.0):
                    false_acc += 1
            T_deliver = truth_at(truth, r["t_deliver_s"])
            if r["T_cam_femur"] is not None and T_deliver is not None:
                e = pose_errors(np.asarray(r["T_cam_femur"]), T_deliver, model.frame)
                r["error_delivered"] = {k: float(v) for k, v in e.items()}
                delivered_errs.append(r["error_delivered"])
        keys = ("translation_mm", "rotation_deg", "coronal_deg", "sagittal_deg", "transverse_deg")
        res["errors"] = {k: _stats([abs(e[k]) if k not in keys[:2] else e[k] for e in frame_errs]) for k in keys}
        res["errors_delivered"] = {k: _stats([e[k] for e in delivered_errs]) for k in keys[:2]}
        res["false_accepts"] = false_acc
        res["frames_without_pose"] = int(sum(r["T_cam_femur"] is None for r in rows))
    return res


def run(cfg, out_dir, args=None):
    """The ``mreg track`` command."""
    if args is not None and getattr(args, "source", None):
        cfg.source = args.source
    from mreg.inference import InferenceError
    from mreg.io.frames import FrameError
    from mreg.io.sources import SourceError
    from mreg.io.mesh import MeshError
    from mreg.registration.icp import RegistrationError
    from mreg.tracking.viewer import ViewerError

    try:
        return track(cfg, out_dir)
    except (TrackError, SourceError, FrameError, MeshError, InferenceError, RegistrationError, ViewerError) as e:
        from mreg.config import UserError  # an unusable source, femur model or checkpoint: say which, no traceback

        raise UserError(str(e)) from e
