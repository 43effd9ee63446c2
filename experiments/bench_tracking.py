"""Benchmark: the online tracking pipeline on fresh twin sequences, with the shipped models.

    python experiments/bench_tracking.py --out runs/bench_tracking [--config.track.tracking.filter=none]

Sequences (experiments/configs/bench_tracking.py; rendered once into ``cache_dir``): static
(camera at 10 positions, 10 frames each), the default hand-held motion and a fast one. Each is
run through ``mreg track``'s runner paced in real time (frames offered at 30 Hz, the newest
waiting in a slot of one, as a camera's queue), so latency and dropped frames are those of a live
camera; throughput is measured separately with every frame processed as fast as possible.

Writes DIR/results.json with the keys below and DIR/dynamic_error.png (error over time):

- ``throughput_hz`` (default motion, fast pacing), ``latency_ms_median`` / ``latency_ms_p95`` (frame
  on the host -> pose out, real-time pacing, all three sequences), ``stage_ms`` (medians);
- ``static_translation_mm_mean`` / ``static_rotation_deg_mean``: accepted poses against the truth
  at the frame's time (paper Table 4 metrics at the distal femur centre);
- ``init_success_rate``: static frames registered from scratch (localise, segment, global
  initialisation) that are accepted and within 5 mm / 5 deg; ``false_accepts``: accepted poses
  more than 5 mm or 5 deg off, over every run and the initialisation test;
- ``dynamic_*`` / ``fast_dynamic_*``: the poses as delivered against the truth at delivery time
  (frame time + latency), every frame with a pose; ``lost_frames``: frames of the two motions
  delivered without an accepted registration (coasting, lost or none); ``reacquire_s_max``;
- ``filters``: the delivered errors of the two motions with each output filter (``kalman``, the
  default; ``none``, the registrations themselves; ``moving_average``, the paper's);
- ``throughput_hz_paper_size``: with the paper's U-Net (base 64, depth 4; random weights, timing
  only): 1000 / (its segment time + the rest of the measured per-frame time).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _sequence_config(cfg, name):
    """The simulate config of one sequence."""
    from mreg.config import load_config

    s = load_config(ROOT / "mreg" / "configs" / "simulate.py")
    s.previews, s.workers = False, 2
    if name == "static":
        s.seed, s.protocol = cfg.static.seed, "static"
        s.static.n_poses, s.static.frames_per_pose = cfg.static.n_poses, cfg.static.frames_per_pose
    else:
        b = cfg[name]
        s.seed, s.protocol, s.hand_held.duration_s = b.seed, "hand_held", b.duration_s
        for k in ("amplitude_deg", "frequency_range_hz", "max_speed_mm_s"):
            if k in b:
                s.hand_held[k] = b[k]
    return s


def rendered(cfg, name):
    """The frames folder of a sequence, rendered by ``mreg simulate`` unless cached (``mreg.demo.rendered``)."""
    from mreg.demo import rendered as rendered_sequence

    return rendered_sequence(_sequence_config(cfg, name), cfg.cache_dir, Path(cfg.cache_dir) / name)


def _run(cfg, pipeline, frames_dir, out_dir, pace):
    return _run_with(cfg.track, pipeline, frames_dir, out_dir, pace)


def _run_with(tcfg, pipeline, frames_dir, out_dir, pace):
    from mreg.io.sources import FrameDirSource
    from mreg.tracking.run import track

    tcfg.pace = pace
    return track(tcfg, out_dir, pipeline=pipeline, source=FrameDirSource(frames_dir))


def init_success(pipeline, frames_dir, n):
    """Each of n static frames registered from scratch: (success rate, false accepts, seconds per frame)."""
    from mreg.geometry.pose_error import pose_errors
    from mreg.io.sources import FrameDirSource

    ok = bad = 0
    times = []
    frames = list(FrameDirSource(frames_dir).frames())[:n]
    for f in frames:
        t0 = time.perf_counter()
        _, est = pipeline.step(pipeline.init_state(), f)
        times.append(time.perf_counter() - t0)
        if not est.accepted:
            continue
        e = pose_errors(est.T_cam_femur_registered, f.truth.T_cam_femur, pipeline.model.frame)
        good = e["translation_mm"] <= 5.0 and e["rotation_deg"] <= 5.0
        ok += good
        bad += not good
    return ok / len(frames), bad, float(np.median(times)), len(frames)


def paper_size_segment_ms(pipeline, frames_dir, repeats=20):
    """Median time of the per-frame segment call with the paper-size U-Net (random weights)."""
    import jax

    from mreg import inference
    from mreg import models
    from mreg.io.sources import FrameDirSource

    net = pipeline.segment.net
    module = models.build_model(dict(net.config.model.to_dict(), **models.PAPER_UNET))
    variables = models.init_variables(module, 0, (1, pipeline.segment.crop, pipeline.segment.crop, net.in_channels))
    seg = inference.Segment(inference.Network(kind="segmenter", module=module, variables=variables, config=net.config, path="paper"))
    f = next(iter(FrameDirSource(frames_dir).frames()))
    centre = np.array(f.shape, np.float32) / 2
    jax.block_until_ready(seg(f.xyz, f.valid, f.rgb, centre)[0])
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(seg(f.xyz, f.valid, f.rgb, centre)[0])
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def motion_speed(frames_dir, model):
    """Speed of the distal femur centre in the camera frame over a sequence: (mean, peak) mm/s."""
    from mreg.geometry import se3_np
    from mreg.io.sources import FrameDirSource

    ts, ps = [], []
    for f in FrameDirSource(frames_dir).frames():
        ts.append(f.timestamp_s)
        ps.append(se3_np.transform_points(f.truth.T_cam_femur, model.distal_centre))
    v = np.linalg.norm(np.diff(ps, axis=0), axis=1) / np.diff(ts)
    return float(v.mean()), float(v.max())


def plot_errors(out_png, runs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for name, path in runs.items():
        rows = [json.loads(line) for line in Path(path).read_text().splitlines()]
        t = [r["timestamp_s"] for r in rows if r.get("error_delivered")]
        for ax, key in zip(axes, ("translation_mm", "rotation_deg")):
            ax.plot(t, [r["error_delivered"][key] for r in rows if r.get("error_delivered")], lw=0.8, label=name)
    axes[0].set_ylabel("translation error (mm)")
    axes[1].set_ylabel("rotation error (deg)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend()
    axes[0].set_title("Pose as delivered vs the truth at delivery time (distal femur centre)")
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


def _mean(res, key, which="errors_delivered"):
    e = (res.get(which) or {}).get(key)
    return None if e is None else e["mean"]


def _fmt(x, nd=2):
    return "—" if x is None else f"{x:.{nd}f}"


def _speed(r, name):
    s = r["speed_mm_s"][name]
    return f"distal femur {s['mean']:.0f} mm/s mean, {s['peak']:.0f} peak"


def report(res, cfg):
    """The results as markdown (written to DIR/results.md, and to ``cfg.docs_path`` when set)."""
    r, st = res, res["stage_ms"]
    lines = [
        "# Tracking on the digital twin (`experiments/bench_tracking.py`)", "",
        f"Written by `python experiments/bench_tracking.py --out DIR` ({res['device']}, "
        f"{res['seconds']:.0f} s). Fresh sequences (seeds {cfg.static.seed}, {cfg.dynamic.seed}, {cfg.fast.seed}; "
        "never used in training), the shipped models, the pipeline as `mreg track` runs it "
        f"(output filter `{cfg.track.tracking.filter}`), frames offered at 30 Hz in real time (the newest "
        "waits in a slot of one). Errors at the distal femur centre (translation) and about the screw axis "
        "(rotation); dynamic errors are those of the pose as delivered against the truth at delivery time.", "",
        "The sequences are of the twin as the run's config.json sets it up (the default twin, or the tidy "
        "bench of `mreg.sim.defaults.TIDY_OVERRIDES`); read these as what the method does on that twin, not "
        "as cadaver figures.", "",
        "| | paper (cadaver, 4-core i7) | mreg |", "|---|---|---|",
        f"| static error | 2.74 mm / 6.66° | {_fmt(r['static_translation_mm_mean'])} mm / {_fmt(r['static_rotation_deg_mean'])}° |",
        f"| dynamic error, default hand-held motion ({_speed(r, 'dynamic')}) | 10–12 mm | "
        f"{_fmt(r['dynamic_translation_mm_mean'])} mm / {_fmt(r['dynamic_rotation_deg_mean'])}° |",
        f"| dynamic error, fast motion ({_speed(r, 'fast')}) | — | {_fmt(r['fast_dynamic_translation_mm_mean'])} mm / "
        f"{_fmt(r['fast_dynamic_rotation_deg_mean'])}° |",
        f"| update rate | 5–6 Hz | {_fmt(r['throughput_hz'], 1)} Hz (every frame, as fast as possible) |",
        f"| latency (frame on the host -> pose) | 188 ms per update | median {_fmt(r['latency_ms_median'], 1)} ms, "
        f"p95 {_fmt(r['latency_ms_p95'], 1)} ms |",
        f"| registration from scratch (static frames) | — | {100 * r['init_success_rate']:.1f} % of {r['init_frames']} "
        f"within 5 mm / 5° and accepted, {_fmt(1e3 * r['init_seconds_median'], 0)} ms median |",
        f"| wrong poses accepted (> 5 mm or 5°) | — | {r['false_accepts']} |",
        f"| frames without an accepted registration (two motions) | — | {r['lost_frames']} "
        f"({r['lost_events']} losses of track) |",
        f"| re-acquisition after a loss (any run) | — | at most {_fmt(r['reacquire_s_max'])} s of camera time |", "",
        "Median time per stage (ms, every frame processed): " + ", ".join(
            f"{k} {_fmt(v, 1)}" for k, v in st.items() if v is not None) + ".", "",
    ]
    if "throughput_hz_paper_size" in r:
        lines += [f"With the paper-size U-Net (base width 64, depth 4; timing only) the segment step takes "
                  f"{_fmt(r['segment_ms_paper_size'], 1)} ms: {_fmt(r['throughput_hz_paper_size'], 1)} Hz.", ""]
    lines += ["Output filters on the same frames (delivered error, mean; translation p95):", "",
              "| filter | default motion | fast motion |", "|---|---|---|"]
    for f, by in r["filters"].items():
        cells = [f"{_fmt(by[n]['translation_mm_mean'])} mm / {_fmt(by[n]['rotation_deg_mean'])}° "
                 f"(p95 {_fmt(by[n]['translation_mm_p95'])} mm)" for n in ("dynamic", "fast")]
        lines.append(f"| {f} | " + " | ".join(cells) + " |")
    lines += ["", "![errors over time](bench_tracking_dynamic_error.png)" if cfg.docs_path else
              "![errors over time](dynamic_error.png)", ""]
    return "\n".join(lines)


def sequence_model(cfg, name):
    """The BoneModel of a sequence's femur: the knee its frames show (session 0 of its simulate config)."""
    from mreg.sim.anatomy import session_knee
    from mreg.tracking.setup import load_model_for

    return load_model_for(cfg.track, session_knee(_sequence_config(cfg, name), 0))


def bench(cfg, out_dir):
    from mreg.tracking.pipeline import Pipeline

    t_start = time.perf_counter()
    frames = {name: rendered(cfg, name) for name in ("static", "dynamic", "fast")}
    base = Pipeline.build(cfg.track, sequence_model(cfg, "static"))
    # each sequence registered to its own twin's femur (the sequences' seeds draw different femurs)
    pipes = {name: dataclasses.replace(base, model=sequence_model(cfg, name)) if name != "static" else base
             for name in ("static", "dynamic", "fast")}
    pipeline = pipes["dynamic"]
    runs = {}
    for name in ("static", "dynamic", "fast"):
        runs[name] = _run(cfg, pipes[name], frames[name], out_dir / name, "real_time")
    speed = _run(cfg, pipeline, frames["dynamic"], out_dir / "throughput", "fast")
    # the output filters side by side on the two motions (same frames, same pacing)
    filters = {"kalman": {n: runs[n] for n in ("dynamic", "fast")}}
    for name in cfg.compare_filters:
        fcfg = cfg.track.copy_and_resolve_references()
        fcfg.tracking.filter = name
        filters[name] = {n: _run_with(fcfg, Pipeline(cfg=fcfg, model=pipes[n].model, localise=base.localise,
                                                        segment=base.segment),
                                      frames[n], out_dir / f"{n}_{name}", "real_time") for n in ("dynamic", "fast")}
    rate, init_false, init_s, n_init = init_success(pipes["static"], frames["static"], int(cfg.init_frames))
    lat = np.concatenate([[r["latency_ms"] for r in map(json.loads, Path(runs[n]["poses"]).read_text().splitlines())]
                          for n in runs])
    stage = {k: (v["median"] if v else None) for k, v in speed["stage_ms"].items()}
    res = {
        "throughput_hz": speed["throughput_hz"],
        "latency_ms_median": float(np.median(lat)), "latency_ms_p95": float(np.percentile(lat, 95)),
        "stage_ms": stage,
        "static_translation_mm_mean": _mean(runs["static"], "translation_mm", "errors"),
        "static_rotation_deg_mean": _mean(runs["static"], "rotation_deg", "errors"),
        "init_success_rate": rate, "init_frames": n_init, "init_seconds_median": init_s,
        "false_accepts": int(sum(r["false_accepts"] for r in runs.values()) + speed["false_accepts"] + init_false),
        "dynamic_translation_mm_mean": _mean(runs["dynamic"], "translation_mm"),
        "dynamic_rotation_deg_mean": _mean(runs["dynamic"], "rotation_deg"),
        "fast_dynamic_translation_mm_mean": _mean(runs["fast"], "translation_mm"),
        "fast_dynamic_rotation_deg_mean": _mean(runs["fast"], "rotation_deg"),
        "lost_frames": int(sum(runs[n]["n_frames"] - runs[n]["accepted"] for n in ("dynamic", "fast"))),
        "lost_events": int(sum(runs[n]["lost_events"] for n in ("dynamic", "fast"))),
        "reacquire_s_max": max(r["reacquire_s_max"] for r in runs.values()),
        "speed_mm_s": {n: dict(zip(("mean", "peak"), motion_speed(frames[n], pipes[n].model))) for n in ("dynamic", "fast")},
        "filters": {f: {n: {"translation_mm_mean": _mean(r, "translation_mm"), "rotation_deg_mean": _mean(r, "rotation_deg"),
                            "translation_mm_p95": (r["errors_delivered"]["translation_mm"] or {}).get("p95")}
                        for n, r in by.items()} for f, by in filters.items()},
        "runs": {n: {k: v for k, v in r.items() if k != "source"} for n, r in runs.items()},
        "throughput_run": {k: v for k, v in speed.items() if k != "source"},
    }
    if cfg.paper_size:
        seg_ms = paper_size_segment_ms(pipeline, frames["dynamic"])
        rest = speed["stage_ms"]["total"]["median"] - speed["stage_ms"]["segment"]["median"]
        res["segment_ms_paper_size"] = seg_ms
        res["throughput_hz_paper_size"] = 1000.0 / (seg_ms + rest)
    plot_errors(out_dir / "dynamic_error.png", {n: runs[n]["errors_file"] for n in ("dynamic", "fast")})
    import jax

    import platform

    res.update(device=f"{jax.devices()[0].platform.upper()}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}",
               seconds=time.perf_counter() - t_start)
    md = report(res, cfg)
    (out_dir / "results.md").write_text(md)
    if cfg.docs_path:
        import shutil

        Path(cfg.docs_path).write_text(md)
        shutil.copy(out_dir / "dynamic_error.png", Path(cfg.docs_path).with_name("bench_tracking_dynamic_error.png"))
    return res


if __name__ == "__main__":
    from mreg.cli import script_main

    sys.exit(script_main(bench, ROOT / "experiments" / "configs" / "bench_tracking.py", description=__doc__))
