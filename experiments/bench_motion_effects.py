"""Benchmark: the hand-held protocol's motion effects (rolling shutter, exposure blur, depth-colour offset).

    python experiments/bench_motion_effects.py --out runs/bench_motion_effects [--config.frames=10] [--config.track_s=4]

Writes DIR/results.json (and DIR/config.json):

- ``speed_mm_s``: median / peak speed of the distal femur centre over the default 45 s hand-held
  motion, ``as_before`` (leg not lifted: the motion of the twin before the leg was lifted off the
  table) and ``now`` (``hand_held.lift_deg``);
- ``seconds_per_frame``: median time of a 640x360 frame, ``today`` (one instant, the whole scene
  posed by the femur), ``motion_off`` (one instant, the leg posed apart from the world-fixed
  parts and flexed: ``camera.motion.enabled = False``) and ``motion_on`` (the defaults), the three
  interleaved on the same frames;
- ``colour_smear_px``: median over frames of the median exposure smear of the femur's pixels,
  and ``colour_smear_px_per_mm_s`` (that smear over the frame's distal speed), with
  ``colour_smear_px_at_median_speed``;
- ``flexion_grid_setup_s``: the knee assemblies on the flexion grid (once per bench, before the timings);
- ``depth_colour_offset_ms`` (the capture session's draw) and ``depth_colour_misalignment_mm_at_47_mm_s``
  (47 mm/s times the offset; the offset range's bound too);
- with ``track_s = S``: ``tracking``: the pipeline (as bench_tracking runs it, real-time pacing,
  the shipped models) on an S-second hand-held sequence of bench_tracking's dynamic seed,
  rendered ``before`` (motion effects off, the whole scene moving with the femur, no lift or
  flexion: the twin before) and ``now`` (the defaults): delivered errors and accepted frames.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.configs import CONFIGS_DIR

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments" / "configs" / "bench_motion_effects.py"


def _speed(traj):
    d = traj["distal_centre_world"]
    v = np.linalg.norm(np.diff(d, axis=0), axis=1) * traj["fps"]
    return {"median": float(np.median(v)), "peak": float(v.max()), "mean": float(v.mean())}


def tracking(seconds, out):
    """bench_tracking's pipeline on a short hand-held sequence rendered before / now (see the module docstring)."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import bench_tracking

    from mreg.config import load_config
    from mreg.sim.run import run as simulate
    from mreg.tracking.pipeline import Pipeline
    from mreg.tracking.setup import load_model_for

    bcfg = load_config(ROOT / "experiments" / "configs" / "bench_tracking.py")
    before = ["camera.motion.enabled=False", "hand_held.leg_only=False", "hand_held.lift_deg=0.0",
              "hand_held.flexion_amplitude_deg=0.0"]
    pipeline = Pipeline.build(bcfg.track, load_model_for(bcfg.track))
    res = {}
    for name, over in (("before", before), ("now", [])):
        s = load_config(CONFIGS_DIR / "simulate.py",
                        ["protocol=hand_held", f"seed={int(bcfg.dynamic.seed)}", f"hand_held.duration_s={seconds}",
                         "previews=False", "workers=2"] + over)
        frames = out / f"frames_{name}"
        simulate(s, frames)
        r = bench_tracking._run_with(bcfg.track.copy_and_resolve_references(), pipeline, frames / "frames", out / f"track_{name}",
                         "real_time")
        res[name] = {"translation_mm_mean": bench_tracking._mean(r, "translation_mm"), "rotation_deg_mean": bench_tracking._mean(r, "rotation_deg"),
                     "accepted": int(r["accepted"]), "n_frames": int(r["n_frames"]),
                     "speed_mm_s": dict(zip(("mean", "peak"), bench_tracking.motion_speed(frames / "frames", pipeline.model)))}
    return res


def hand_held_speeds(cfg, b, specs):
    """({"as_before", "now"}: distal-centre speed summaries, per-frame distal speed (mm/s) of the motion now)."""
    from mreg.sim import motion

    fr = b.knee.femur_frame
    h = cfg.hand_held
    traj_now = specs[0]["motion"].pose_at.leg_motion
    ts = np.arange(len(specs)) / float(h.fps)
    distal = lambda T: T[:, :3, :3] @ fr.distal_centre + T[:, :3, 3]  # noqa: E731
    now = {"distal_centre_world": distal(traj_now.poses(ts)), "fps": float(h.fps)}
    before = motion.hand_held_motion(fr.head_centre, np.eye(4), distal_centre_femur=fr.distal_centre,
                                     duration_s=float(h.duration_s), fps=float(h.fps), amplitude_deg=tuple(h.amplitude_deg),
                                     frequency_range_hz=tuple(h.frequency_range_hz), max_speed_mm_s=float(h.max_speed_mm_s),
                                     flexion_range_deg=(b.knee.flexion_deg, b.knee.flexion_deg), seed=int(cfg.seed))
    speeds = np.linalg.norm(np.gradient(now["distal_centre_world"], axis=0), axis=1) * float(h.fps)
    return {"as_before": _speed(before), "now": _speed(now)}, speeds


def leg_rig_on_grid(b, specs):
    """(the bench's leg rig, seconds to build it and assemble the knee on the flexion grid: once per bench)."""
    from mreg.sim import motion_effects

    t0 = time.perf_counter()
    rig = motion_effects.leg_rig(b)
    for s in specs[::10]:
        rig.T_femur_bone(s["motion"].pose_at(s["timestamp_s"])[2])
    return rig, time.perf_counter() - t0


def frame_seconds(b, b_off, rc, spec, seed):
    """{"today", "motion_off", "motion_on"}: seconds of one frame captured each way (same frame, same seed)."""
    from mreg.sim import capture

    rng = lambda: np.random.default_rng(int(seed))  # noqa: E731
    t0 = time.perf_counter()
    capture.capture_frame(b, spec["T_world_cam"], spec["T_world_femur"], timestamp_s=spec["timestamp_s"], rng=rng(),
                          raycaster=rc.posed(spec["T_world_femur"]))
    today = time.perf_counter() - t0
    t0 = time.perf_counter()
    capture.capture_frame(b_off, None, None, timestamp_s=spec["timestamp_s"], rng=rng(), motion=spec["motion"])
    motion_off = time.perf_counter() - t0
    t0 = time.perf_counter()
    capture.capture_frame(b, None, None, timestamp_s=spec["timestamp_s"], rng=rng(), motion=spec["motion"])
    return {"today": today, "motion_off": motion_off, "motion_on": time.perf_counter() - t0}


def colour_smear(b, rig, spec):
    """Median colour exposure smear (px) of the femur's pixels in a frame, or None without femur pixels."""
    from mreg.sim import motion_effects

    me = b.motion_effects
    eye = np.eye(4)
    flex = spec["motion"].pose_at(spec["timestamp_s"])[2]
    grc = rig.raycaster(flex)
    col_times = lambda rows: motion_effects.row_times(spec["timestamp_s"], me.colour_readout_s, b.cam.colour.height, rows)  # noqa: E731
    cv = motion_effects.render_rolling(rig, grc, spec["motion"], col_times, b.cam.K_colour, eye, b.cam.colour.width,
                            b.cam.colour.height, ("label", "geometry_id"), me.bands, True)
    su, sv = motion_effects.smear_px(rig, grc, spec["motion"], cv, eye, me.colour_exposure_s)
    fem = cv["label"] == 1
    return float(np.median(np.hypot(su, sv)[fem])) if fem.any() else None


def main(cfg, out_dir):
    from mreg.config import load_config
    from mreg.sim import capture
    from mreg.sim.run import protocol_frames

    out = Path(out_dir)
    sim = load_config(CONFIGS_DIR / "simulate.py", ["protocol=hand_held"])
    b = capture.make_bench(sim, 0)
    specs = protocol_frames(b, sim)
    res = {}
    res["speed_mm_s"], speeds = hand_held_speeds(sim, b, specs)
    b_off = dataclasses.replace(b, motion_effects=dataclasses.replace(b.motion_effects, enabled=False))
    rc = capture.raycaster_for(b, np.eye(4))
    picks = np.linspace(30, len(specs) - 30, int(cfg.frames)).astype(int)
    rig, res["flexion_grid_setup_s"] = leg_rig_on_grid(b, specs)
    times = {"today": [], "motion_off": [], "motion_on": []}
    smear, per_speed = [], []
    for k in picks:
        for name, seconds in frame_seconds(b, b_off, rc, specs[k], k).items():
            times[name].append(seconds)
        m = colour_smear(b, rig, specs[k])
        if m is not None:
            smear.append(m)
            per_speed.append(m / max(speeds[k], 1e-6))
    med_speed = res["speed_mm_s"]["now"]["median"]
    res["seconds_per_frame"] = {k: float(np.median(v)) for k, v in times.items()}
    res["seconds_per_frame"]["image_size"] = [int(b.cam.colour.width), int(b.cam.colour.height)]
    res["colour_smear_px"] = float(np.median(smear))
    res["colour_smear_px_per_mm_s"] = float(np.median(per_speed))
    res["colour_smear_px_at_median_speed"] = float(np.median(per_speed) * med_speed)
    off_ms = b.motion_effects.depth_colour_offset_s * 1e3
    res["depth_colour_offset_ms"] = off_ms
    res["depth_colour_misalignment_mm_at_47_mm_s"] = abs(off_ms) * 47.0 / 1e3
    res["depth_colour_misalignment_mm_at_47_mm_s_range_bound"] = max(abs(x) for x in sim.camera.motion.depth_colour_offset_ms) * 47.0 / 1e3
    res["frames"] = int(len(picks))
    if cfg.track_s > 0:
        res["tracking"] = tracking(float(cfg.track_s), out)
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
