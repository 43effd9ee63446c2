"""`mreg demo`: the paper's static and dynamic experiments, shortened, end to end, and their report.

Renders the two sequences of one bench (mreg/configs/demo.py), tracks each with the shipped
models as `mreg track` does (every static frame; the motion offered in real time, the newest frame
waiting in a slot of one, as from a live camera), and writes DIR/results.json (``static``, ``dynamic``: error summaries;
``update_ms``; ``seconds``), DIR/report.md with the paper's tables beside mreg's figures, and the
plots (``mreg.report``). ``mreg report DIR`` rebuilds the report from those files.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import time
from pathlib import Path

import numpy as np

from mreg import report


def sequence_config(cfg, name):
    """The simulate config of the ``static`` or ``dynamic`` sequence of the demo's bench."""
    sim = cfg.track.sim.copy_and_resolve_references()
    sim.seed, sim.previews = int(cfg.seed), False
    if name == "static":
        sim.protocol = "static"
        sim.static.n_poses, sim.static.frames_per_pose = int(cfg.static.n_poses), int(cfg.static.frames_per_pose)
    else:
        sim.protocol = "hand_held"
        sim.hand_held.duration_s = float(cfg.dynamic.duration_s)
    return sim


def rendered(sim_cfg, cache_dir, fallback_dir):
    """The frames folder of a sequence: rendered by `mreg simulate` into ``cache_dir`` (keyed by the
    config) unless already there; into ``fallback_dir`` when ``cache_dir`` is ""."""
    from mreg.config import to_dict
    from mreg.sim.run import run as simulate

    if cache_dir:
        key = hashlib.sha1(json.dumps(to_dict(sim_cfg), sort_keys=True).encode()).hexdigest()[:12]
        out = Path(cache_dir) / f"{sim_cfg.protocol}_{key}"
    else:
        out = Path(fallback_dir)
    if not (out / "results.json").is_file():
        res = simulate(sim_cfg.copy_and_resolve_references(), out)  # simulate resolves its copy (anatomy), not the key's
        (out / "results.json").write_text(json.dumps(res, default=str))
    return out / "frames"


def device_description():
    """The machine a run measured on: "CPU, 2 cores, x86_64" (JAX's platform, the cores, the processor)."""
    import jax

    return f"{jax.devices()[0].platform.upper()}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}"


def update_times_ms(poses_path):
    """The pipeline's update time (ms) of every frame of a run's poses.jsonl."""
    rows = [json.loads(line) for line in Path(poses_path).read_text().splitlines() if line.strip()]
    return [r["stage_ms"].get("total") for r in rows]


SEQUENCES = ("static", "dynamic")


def track_sequences(cfg, out_dir, names=SEQUENCES, sims=None):
    """Render (cached) and track the named sequences of the demo config's bench with the shipped models,
    as `mreg track` does (every static frame; a motion offered in real time). ``sims``: {name: simulate
    config} of sequences other than ``sequence_config(cfg, name)`` (e.g. another motion of the bench).
    Writes each run into DIR/NAME; returns ({name: the run's results}, the bench's knee)."""
    from mreg.io.sources import FrameDirSource
    from mreg.sim.capture import make_bench
    from mreg.tracking.pipeline import Pipeline
    from mreg.tracking.run import track
    from mreg.tracking.setup import load_model_for

    out_dir = Path(out_dir)
    given = sims or {}
    sims = {name: given[name] if name in given else sequence_config(cfg, name) for name in names}
    frames = {name: rendered(s, cfg.cache_dir, out_dir / f"frames_{name}") for name, s in sims.items()}
    knee = make_bench(sims[names[0]], 0).knee  # the patient: every sequence is of this bench
    tcfg = cfg.track.copy_and_resolve_references()
    pipeline = Pipeline.build(tcfg, load_model_for(tcfg, knee))
    runs = {}
    for name in names:
        still = sims[name].protocol == "static"
        tcfg.pace = "fast" if still else "real_time"  # every static frame; a motion as a live camera
        tcfg.output.overlay_every = 0 if still else int(cfg.overlay_every)
        runs[name] = track(tcfg, out_dir / name, pipeline=pipeline, source=FrameDirSource(frames[name]))
    return runs, knee


def sequence_results(runs, out_dir):
    """The error and timing summaries of tracked sequences (``track_sequences``' runs in DIR): ``static``
    (accepted registrations at each frame's time), ``dynamic`` (the pose as delivered), ``update_ms``,
    ``false_accepts``; the dynamic run's throughput and latency."""
    out_dir = Path(out_dir)
    res, upd = {}, {name: update_times_ms(out_dir / name / "poses.jsonl") for name in runs}
    if "static" in runs:
        err = report.read_errors(out_dir / "static" / "errors.jsonl", "error")
        res["static"] = dict(report.error_summary(err), accepted=runs["static"]["accepted"],
                             frames=runs["static"]["n_frames"])
    if "dynamic" in runs:
        res["dynamic"] = motion_summary(runs["dynamic"], out_dir / "dynamic")
        res["throughput_hz"] = runs["dynamic"]["throughput_hz"]
        res["latency_ms_median"] = runs["dynamic"]["latency_ms"]["median"]
    res["update_ms"] = dict(report.summary([u for name in runs for u in upd[name]]),
                            **{name: report.summary(upd[name]) for name in runs})
    res["false_accepts"] = int(sum(run["false_accepts"] for run in runs.values()))
    return res


def motion_summary(run, run_dir):
    """The error summary of a tracked motion (DIR/errors.jsonl: the pose as delivered, latency counts) and
    its frames without a pose."""
    err = report.read_errors(Path(run_dir) / "errors.jsonl", "error_delivered")
    return dict(report.error_summary(err, report.ERROR_KEYS[:2]), frames_without_pose=run["frames_without_pose"])


def run(cfg, out_dir, args=None):
    """The `mreg demo` command."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    runs, knee = track_sequences(cfg, out_dir)
    res = sequence_results(runs, out_dir)
    res["files"] = {"static_errors": "static/errors.jsonl", "dynamic_errors": "dynamic/errors.jsonl"}
    res["run"] = {"static_frames": runs["static"]["n_frames"], "static_poses": int(cfg.static.n_poses),
                  "dynamic_frames": runs["dynamic"]["n_frames"] + runs["dynamic"]["frames_dropped_by_pacing"],
                  "dynamic_frames_processed": runs["dynamic"]["n_frames"], "dynamic_s": float(cfg.dynamic.duration_s),
                  "femur": knee.femur_source.instance, "femur_mesh": knee.femur_source.path,
                  "device": device_description()}
    overlays = sorted((out_dir / "dynamic" / "overlays").glob("*.png"))
    if overlays:
        shutil.copy(overlays[0], out_dir / "overlay.png")
        res["overlay"] = "overlay.png"
    res["seconds"] = time.perf_counter() - t_start
    (out_dir / "results.json").write_text(json.dumps(res, indent=2, default=_json_default))
    path = report.write_report(out_dir, res)
    print(report.paper_table(res))
    print(f"report: {path}")
    return res


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(type(o))


def report_cmd(directory):
    """`mreg report DIR`: rebuild DIR/report.md and its plots from DIR/results.json."""
    return report.write_report(directory)
