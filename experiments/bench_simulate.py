"""Benchmark: seconds per simulated frame (render + D415 noise + RGB) at 1280x720 and 640x360.

    python experiments/bench_simulate.py --out DIR [--config.repeats=9 ...]    -> DIR/results.json

One frame at a time (latency), after warm-up, median and minimum of the repeats, with the
1-minute load average before and after (the machine is shared: compare runs at similar load):
``1280x720`` / ``640x360`` with capture_frame's colour branch on a worker thread (the default),
``1280x720_colour_process`` with it in a child process (``camera.colour_worker="process"``).
Target (issue 2): <= 0.25 s per 1280x720 frame on the 2-core machine (``meets_target``: the
faster of the two). ``cast = "exact"`` measures one ray per pixel instead of the adaptive cast.

Also the generation throughput (``processes``, default one per CPU): that many fresh
processes, each pinned to its own core, capture frames side by side (`mreg simulate` and
`mreg make-dataset` run such workers, unpinned); ``throughput_seconds_per_frame_*`` is the wall
time over all their frames divided by the frame count.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.config import ConfigError
from mreg.configs import CONFIGS_DIR

CONFIG = Path(__file__).parent / "configs" / "bench_simulate.py"


def _setup(width, height, n_poses, cast="adaptive", colour_worker="thread"):
    from mreg.config import load_config
    from mreg.sim import capture, motion
    from mreg.sim.leg import leg_axes

    cfg = load_config(CONFIGS_DIR / "simulate.py",
                      [f"camera.width={width}", f"camera.height={height}", "tracker.probe_points=300", f"camera.cast={cast}",
                      f"camera.colour_worker={colour_worker}"])
    b = capture.make_bench(cfg, 0)
    fr = b.knee.femur_frame
    axes = leg_axes(b.knee)
    rng = np.random.default_rng(0)
    poses = motion.static_protocol(n_poses, 1, fr.distal_centre, rng=rng, up_world=axes.up, image_up_world=axes.thigh_up,
                                   distance_range_mm=(450.0, 550.0))
    return b, poses, capture.raycaster_for(b, np.eye(4))


def bench_mode(width, height, repeats, cast, colour_worker="thread"):
    from mreg.sim import capture

    b, poses, rc = _setup(width, height, repeats + 1, cast, colour_worker)
    times = []
    for i, p in enumerate(poses):
        t0 = time.perf_counter()
        capture.capture_frame(b, p["T_world_cam"], np.eye(4), rng=np.random.default_rng(i), raycaster=rc, shade_seed=i)
        times.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(times[1:])), "min_s": float(np.min(times[1:])), "n": len(times) - 1}


def _worker(core, width, height, n_frames, cast, start, results):
    from mreg.cpu import pin_to_cpus
    from mreg.sim import capture

    pin_to_cpus(1, start=core)
    b, poses, rc = _setup(width, height, n_frames + 1, cast)
    capture.capture_frame(b, poses[0]["T_world_cam"], np.eye(4), rng=np.random.default_rng(0), raycaster=rc, shade_seed=0)
    start.wait()  # all workers warmed up: the timed part starts together
    t0 = time.perf_counter()
    for i, p in enumerate(poses[1:]):
        capture.capture_frame(b, p["T_world_cam"], np.eye(4), rng=np.random.default_rng(i + 1), raycaster=rc, shade_seed=i + 1)
    results.put((t0, time.perf_counter()))


def bench_throughput(width, height, n_frames, processes, cast):
    """Wall seconds per frame with ``processes`` pinned worker processes capturing side by side."""
    ctx = mp.get_context("spawn")
    start, results = ctx.Barrier(processes + 1), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(k, width, height, n_frames, cast, start, results)) for k in range(processes)]
    for p in procs:
        p.start()
    start.wait()
    spans = [results.get() for _ in procs]
    for p in procs:
        p.join()
    wall = max(t1 for _, t1 in spans) - min(t0 for t0, _ in spans)
    return {"seconds_per_frame": wall / (n_frames * processes), "processes": processes, "frames": n_frames * processes,
            "wall_s": wall}


def main(cfg, out_dir):
    if cfg.cast not in ("adaptive", "exact"):
        raise ConfigError(f"cast is 'adaptive' or 'exact'; got {cfg.cast!r}")
    repeats, processes, frames, cast = int(cfg.repeats), int(cfg.processes), int(cfg.throughput_frames), str(cfg.cast)
    res = {"cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0], "cast": cast}
    for w, h in ((1280, 720), (640, 360)):
        res[f"{w}x{h}"] = bench_mode(w, h, repeats, cast)
        if processes > 0:
            res[f"throughput_{w}x{h}"] = bench_throughput(w, h, frames, processes, cast)
            res[f"throughput_seconds_per_frame_{w}x{h}"] = res[f"throughput_{w}x{h}"]["seconds_per_frame"]
    res["load_avg_1min_after"] = os.getloadavg()[0]
    # one frame at a time with the colour camera in a child process (camera.colour_worker="process")
    res["1280x720_colour_process"] = bench_mode(1280, 720, repeats, cast, "process")
    res["seconds_per_frame_1280x720"] = res["1280x720"]["median_s"]
    res["seconds_per_frame_1280x720_colour_process"] = res["1280x720_colour_process"]["median_s"]
    res["target_s_1280x720"] = 0.25
    res["meets_target"] = min(res["seconds_per_frame_1280x720"], res["seconds_per_frame_1280x720_colour_process"]) <= 0.25
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
