"""What a per-device depth correction buys: learned from one D415's tracked captures, judged on new ones.

    python experiments/depth_correction.py --out DIR [--config.train_sessions=4 ...]

The twin's sessions draw their D415 from a small pool (experiments/configs/depth_correction.py).
The correction (``mreg.data.depth_correction``) is fitted to the femur pixels of the training
captures of one unit, with the femur pose of each capture taken from

- ``truth``: the simulator (an upper bound: a perfectly tracked bench);
- ``tracker``: the bench's tracker chain, as the paper's eq. 1 gives it: the femur marker's and the
  camera marker's readings and the session's hand-eye calibration (with its error), and the marker's
  mount on the bone;
- ``self``: the registrations themselves, without a tracker: each training capture is registered on
  its own depth, the correction fitted, the captures registered again on the corrected depth, the
  correction refitted (``self_rounds``). Each pose then absorbs the part of the error that moves the
  femur rigidly.

Test captures: new sessions of the same unit, and sessions of another unit (what the correction
costs on the wrong device). Each capture's visible femur pixels (the simulator's mask) are registered
by the tracking ICP from the true pose, before and after the correction; the table gives the mean
registration error at the distal centre and the depth error's RMS over the femur pixels.
Writes DIR/results.json, DIR/correction_<poses>.npz, DIR/depth_correction.png and DIR/table.md
(also to ``docs_path`` when set).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mreg.cli import script_main
from mreg.report import write_markdown

CONFIG = Path(__file__).parent / "configs" / "depth_correction.py"


def sessions_by_unit(sim, n):
    """{unit_id: [session, ...]} of the first n sessions, in the order the units first appear."""
    from mreg.sim import d415_device, d415_noise
    from mreg.sim.scene_parts import MATERIALS

    units = {}
    for s in range(n):
        unit = d415_device.draw_unit(sim.camera.device, int(sim.seed), s, d415_noise.default_noise_config(), MATERIALS)
        units.setdefault(int(unit.unit_id), []).append(s)
    return units


def render_session(sim, session, n_poses):
    """The static captures of one session: [(frame record, T_depth_colour as the unit reports it)], its knee."""
    from mreg.geometry import se3_np
    from mreg.sim import d415_device
    from mreg.sim.capture import capture_frame, make_bench, raycaster_for
    from mreg.sim.run import protocol_frames

    sim = sim.copy_and_resolve_references()
    sim.protocol, sim.static.n_poses, sim.static.frames_per_pose = "static", int(n_poses), 1
    bench = make_bench(sim, session=session)
    T_depth_colour = d415_device.reported_cam(bench.cam, bench.device).T_depth_colour
    T_cam_camMarker = se3_np.inverse(bench.T_camMarker_cam_calibrated)
    frames = []
    for i, spec in enumerate(protocol_frames(bench, sim)):
        T_wf = np.asarray(spec["T_world_femur"])
        fr = capture_frame(bench, spec["T_world_cam"], T_wf, timestamp_s=spec["timestamp_s"],
                           rng=np.random.default_rng([int(sim.seed), session, i, 5]),
                           raycaster=raycaster_for(bench, T_wf), shade_seed=i)
        fr["T_cam_femur_tracker"] = (T_cam_camMarker @ se3_np.inverse(fr["T_tracker_camMarker"])
                                     @ fr["T_tracker_femurMarker"] @ bench.T_femurMarker_femur)
        frames.append(fr)
    return frames, T_depth_colour, bench.knee


def femur_points(frame, stride, max_points):
    """(points (max_points, 3) float32, weights) of the frame's visible femur pixels, padded."""
    mask = (frame["label"] == 1) & frame["valid"]
    p = frame["xyz"][::stride, ::stride][mask[::stride, ::stride]]
    idx = np.linspace(0, len(p) - 1, min(max_points, len(p))).astype(int) if len(p) else np.zeros(0, int)
    points = np.zeros((max_points, 3), np.float32)
    weights = np.zeros(max_points, np.float32)
    points[:len(idx)], weights[:len(idx)] = p[idx], 1.0
    return points, weights


def register(model, icp_cfg, points, weights, T_cam_femur_start):
    """The tracking ICP from ``T_cam_femur_start``: the registered T_cam_femur (float64)."""
    import jax.numpy as jnp

    from mreg.geometry import se3_np
    from mreg.registration import icp

    r = icp.to_numpy(icp.icp(model.field, jnp.asarray(points), jnp.asarray(weights),
                             jnp.asarray(se3_np.inverse(T_cam_femur_start), jnp.float32), cfg=icp_cfg))
    return se3_np.inverse(np.asarray(r.pose, np.float64))


def pose_error(T_est, T_true, centre):
    """(mm at the distal centre, deg) of T_est against T_true."""
    from mreg.geometry import se3_np

    d = np.linalg.norm(se3_np.transform_points(T_est, centre) - se3_np.transform_points(T_true, centre))
    return float(d), float(se3_np.rotation_angle_deg(T_est[:3, :3].T @ T_true[:3, :3]))


def corrected(frame, correction):
    """The frame record with its point map corrected (a shallow copy)."""
    from mreg.data import depth_correction

    out = dict(frame)
    out["xyz"] = np.asarray(depth_correction.apply(correction, frame["xyz"], frame["valid"]))
    return out


def evaluate(captures, correction, ctx):
    """Per capture: registration error before / after, depth-error RMS before / after (over the femur pixels)."""
    from mreg.data import depth_correction

    rows = []
    for fr, T_dc in captures:
        row = {}
        for name, f in (("before", fr), ("after", corrected(fr, correction) if correction is not None else fr)):
            T = register(ctx["model"], ctx["icp_cfg"], *femur_points(f, ctx["stride"], ctx["max_points"]), fr["T_cam_femur"])
            mm, deg = pose_error(T, fr["T_cam_femur"], ctx["centre"])
            s = depth_correction.depth_samples(f["xyz"], (f["label"] == 1) & f["valid"], fr["T_cam_femur"], ctx["mesh"], T_dc,
                                 max_abs_mm=ctx["max_abs_mm"])
            rms = float(np.sqrt(np.mean(s[:, 3] ** 2))) if len(s) else float("nan")
            row[name] = dict(translation_mm=mm, rotation_deg=deg, depth_rms_mm=rms)
        rows.append(row)
    return rows


def fit_correction(captures, ctx, poses_from, cfg):
    """The correction calibrated with the training poses of ``poses_from`` ("truth" | "tracker" | "self")."""
    from mreg.data import depth_correction

    cc = cfg.correction
    T_dc = captures[0][1]
    kw = dict(grid_shape=tuple(cc.grid_shape), x_range=tuple(cc.x_range), y_range=tuple(cc.y_range),
              z_ref_mm=float(cc.z_ref_mm), smoothness=float(cc.smoothness), prior=float(cc.prior),
              max_abs_mm=ctx["max_abs_mm"])
    maps = [(fr["xyz"], (fr["label"] == 1) & fr["valid"]) for fr, _ in captures]
    truth = [fr["T_cam_femur"] for fr, _ in captures]
    if poses_from in ("truth", "tracker"):
        poses = truth if poses_from == "truth" else [fr["T_cam_femur_tracker"] for fr, _ in captures]
        return depth_correction.calibrate(maps, poses, ctx["mesh"], T_dc, rounds=int(cfg.rounds), extrinsics=bool(cfg.extrinsics), **kw)
    if poses_from != "self":
        raise ValueError(f"poses_from must be 'truth', 'tracker' or 'self', got {poses_from!r}")
    correction = None  # each pose absorbs a rigid error of its capture: the extrinsics cannot be found
    for _ in range(int(cfg.self_rounds)):
        poses = []
        for (fr, _), T0 in zip(captures, truth):
            f = fr if correction is None else corrected(fr, correction)
            poses.append(register(ctx["model"], ctx["icp_cfg"], *femur_points(f, ctx["stride"], ctx["max_points"]), T0))
        correction = depth_correction.calibrate(maps, poses, ctx["mesh"], T_dc, extrinsics=False, **kw)
    return correction


def extrinsics_change(correction):
    """How far the correction moved the reported depth-to-colour extrinsics: {mm, deg}."""
    from mreg.geometry import se3_np

    D = np.asarray(correction.T_colour_depth, np.float64) @ np.asarray(correction.T_depth_colour, np.float64)
    return {"mm": float(np.linalg.norm(D[:3, 3])), "deg": float(se3_np.rotation_angle_deg(D[:3, :3]))}


def _mean(rows, when, key):
    return float(np.mean([r[when][key] for r in rows]))


def summary(rows):
    return {when: {k: _mean(rows, when, k) for k in ("translation_mm", "rotation_deg", "depth_rms_mm")}
            for when in ("before", "after")} | {"n": len(rows)}


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    groups = [(src, test) for src in results["corrections"] for test in ("same_unit", "other_unit")]
    x = np.arange(len(groups))
    for k, key in enumerate(("translation_mm", "depth_rms_mm")):
        before = [results["corrections"][s][t]["before"][key] for s, t in groups]
        after = [results["corrections"][s][t]["after"][key] for s, t in groups]
        ax[k].bar(x - 0.2, before, 0.4, label="uncorrected")
        ax[k].bar(x + 0.2, after, 0.4, label="corrected")
        ax[k].set_xticks(x, [f"{s}\n{t}" for s, t in groups], fontsize=8)
        ax[k].set_ylabel({"translation_mm": "registration error (mm)", "depth_rms_mm": "depth error RMS (mm)"}[key])
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


POSES = {"truth": "the simulator's (an upper bound)", "tracker": "the tracker chain's (eq. 1)",
         "self": "the registrations' (no tracker)"}
TESTS = {"train": "training captures", "same_unit": "new sessions, same unit", "other_unit": "another unit"}


def table(results):
    """The markdown table of a run's results."""
    lines = ["| training poses | test captures | n | registration error (mm) | rotation (deg) | depth error RMS (mm) |",
             "|---|---|---|---|---|---|"]
    for src, v in results["corrections"].items():
        for test in ("same_unit", "other_unit", "train"):
            r = v[test]
            cell = lambda k: f"{r['before'][k]:.2f} -> **{r['after'][k]:.2f}**"  # noqa: E731
            lines.append(f"| {POSES.get(src, src)} | {TESTS[test]} | {r['n']} | {cell('translation_mm')} | "
                         f"{cell('rotation_deg')} | {cell('depth_rms_mm') if test != 'train' else '-'} |")
    return "\n".join(lines) + "\n"


def main(cfg, out_dir):
    from mreg.data import depth_correction
    from mreg.tracking.pipeline import icp_config
    from mreg.tracking.setup import load_model_for

    t0 = time.perf_counter()
    sim = cfg.track.sim.copy_and_resolve_references()
    sim.seed = int(cfg.seed)
    units = sessions_by_unit(sim, int(cfg.max_sessions))
    n_same = int(cfg.train_sessions) + int(cfg.test_sessions)
    unit, sessions = next(((u, s) for u, s in units.items() if len(s) >= n_same), (None, None))
    other = next((u for u, s in units.items() if u != unit and len(s) >= int(cfg.test_sessions)), None)
    if unit is None or other is None:
        raise ValueError(f"the first {cfg.max_sessions} sessions do not revisit a unit {n_same} times: raise max_sessions")
    plan = {"train": sessions[:int(cfg.train_sessions)], "same_unit": sessions[int(cfg.train_sessions):n_same],
            "other_unit": units[other][:int(cfg.test_sessions)]}
    captures, knee = {k: [] for k in plan}, None
    for split, ss in plan.items():
        for s in tqdm(ss, desc=f"render {split}"):
            frames, T_dc, knee = render_session(sim, s, int(cfg.poses))
            captures[split] += [(fr, T_dc) for fr in frames]
    tcfg = cfg.track.copy_and_resolve_references()
    model = load_model_for(tcfg, knee)
    ctx = dict(model=model, icp_cfg=icp_config(tcfg.icp), centre=model.distal_centre, mesh=knee.meshes["femur"],
               stride=int(cfg.point_stride), max_points=int(cfg.max_points), max_abs_mm=float(cfg.sample_max_abs_mm))
    results = {"unit": unit, "other_unit": other, "sessions": plan, "corrections": {}}
    for src in tqdm(tuple(cfg.poses_from), desc="fit"):
        corr = fit_correction(captures["train"], ctx, src, cfg)
        depth_correction.save(corr, Path(out_dir) / f"correction_{src}.npz")
        results["corrections"][src] = {
            "train": summary(evaluate(captures["train"], corr, ctx)),
            "same_unit": summary(evaluate(captures["same_unit"], corr, ctx)),
            "other_unit": summary(evaluate(captures["other_unit"], corr, ctx)),
            "bias_rms_mm": float(np.sqrt(np.mean(np.square(corr.bias_mm)))),
            "extrinsics_change": extrinsics_change(corr)}
    plot(results, Path(out_dir) / "depth_correction.png")
    write_markdown(table(results), out_dir, docs_path=cfg.docs_path)
    results["seconds"] = round(time.perf_counter() - t0, 1)
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
