"""The paper's two experiments at its sizes, end to end on the demo's bench: its Tables 4-6 and Fig. 7 beside mreg's.

    mreg experiment paper --out DIR [--config.motions=(1,2,3) ...] [--config.docs_path=docs/paper_table.md]

Stage 1 (static): the camera at ``demo.static.n_poses`` positions about the fixed knee,
``demo.static.frames_per_pose`` frames each, every frame tracked as `mreg demo` does; the errors
of the accepted registrations at each frame's time, at the distal femur centre and about the screw
axis with its coronal / sagittal / transverse components (mreg.geometry.pose_error), against two
ground truths: the simulator's truth, and the paper's tracker chain (eq. 1: the frame record's
tracker poses T_tracker_camMarker, T_tracker_femurMarker with the bench's calibrated hand-eye
transform T_camMarker_cam and its femur-marker registration T_femurMarker_femur, the ones the
labeller and the optical tracker use; the twin's femur-marker registration is the marker's true
mount, so the chain's error is the hand-eye calibration's and the tracker's). The paper's figures are
against its tracker chain; the chain's own error from the truth is reported beside them.

Stage 2 (dynamic): one hand-held motion of the same knee per ``motions`` entry (its
``hand_held.motion_seed``), offered in real time; the error of the pose as delivered (latency
counts) against the truth at delivery time.

Writes DIR/results.json (every number of the tables), DIR/table.md (also to ``docs_path`` when
set), DIR/static_errors.png and DIR/static_errors_tracker_chain.png (the paper's Fig. 7) and
DIR/dynamic_error_motion_N.png; each sequence's run in DIR/NAME (poses.jsonl, errors.jsonl).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from mreg import report
from mreg.cli import script_main
from mreg.report import write_markdown

CONFIG = Path(__file__).parent / "configs" / "paper.py"


def sequence_configs(demo_cfg, motions):
    """The simulate configs of the experiment's sequences on the demo's bench: {"static": its static
    sequence, "motion_N": its hand-held sequence drawn with hand_held.motion_seed = motions[N - 1]}."""
    from mreg import demo

    sims = {"static": demo.sequence_config(demo_cfg, "static")}
    for k, seed in enumerate(motions, 1):
        sim = demo.sequence_config(demo_cfg, "dynamic")
        sim.hand_held.motion_seed = int(seed)
        sims[f"motion_{k}"] = sim
    return sims


def tracker_chain(T_tracker_camMarker, T_tracker_femurMarker, T_camMarker_cam, T_femurMarker_femur):
    """T_cam_femur (..., 4, 4) by the paper's tracker chain (eq. 1, then the femur-marker registration)
    from tracker poses (..., 4, 4) and the bench's calibrations as it knows them."""
    from mreg.sim.optical_tracker import T_cam_femur_from_tracker

    return T_cam_femur_from_tracker(np.asarray(T_tracker_camMarker, np.float64), np.asarray(T_tracker_femurMarker, np.float64),
                                    np.asarray(T_camMarker_cam, np.float64), np.asarray(T_femurMarker_femur, np.float64))


def frame_poses(frames_dir):
    """{index: (T_tracker_camMarker, T_tracker_femurMarker, T_cam_femur)} of a frames folder's records
    (only those keys read)."""
    out = {}
    for path in sorted(Path(frames_dir).glob("*.npz")):
        if path.name.endswith(".tmp.npz"):
            continue
        with np.load(path, allow_pickle=False) as z:
            out[int(path.stem)] = tuple(np.asarray(z[k], np.float64)
                                        for k in ("T_tracker_camMarker", "T_tracker_femurMarker", "T_cam_femur"))
    return out


def _jsonl(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def error_dicts(T_est, T_true, femur_frame):
    """[{error key: value}] of estimates (N, 4, 4) against ground truths (N, 4, 4) (pose_errors, per pose)."""
    from mreg.geometry.pose_error import pose_errors

    if len(T_est) == 0:
        return []
    e = pose_errors(np.asarray(T_est, np.float64), np.asarray(T_true, np.float64), femur_frame)
    return [{k: float(v[i]) for k, v in e.items()} for i in range(len(T_est))]


def static_chain_errors(run_dir, frames_dir, femur_frame):
    """(errors of the accepted registrations against the tracker chain, errors of the tracker chain
    against the simulator's truth at every frame) of a static run (DIR/poses.jsonl) on its frames
    (the bench's calibrations from the session.npz beside them)."""
    with np.load(Path(frames_dir).parent / "session.npz") as session:
        T_camMarker_cam, T_femurMarker_femur = session["T_camMarker_cam_calibrated"], session["T_femurMarker_femur_true"]
    poses = frame_poses(frames_dir)
    index = sorted(poses)
    T_chain = dict(zip(index, tracker_chain(np.stack([poses[i][0] for i in index]), np.stack([poses[i][1] for i in index]),
                                            T_camMarker_cam, T_femurMarker_femur)))
    chain = error_dicts(np.stack([T_chain[i] for i in index]), np.stack([poses[i][2] for i in index]), femur_frame)
    accepted = [r for r in _jsonl(Path(run_dir) / "poses.jsonl") if r["accepted"] and r["T_cam_femur_estimated"] is not None]
    est = error_dicts(np.array([r["T_cam_femur_estimated"] for r in accepted]).reshape(-1, 4, 4),
                      np.array([T_chain[r["index"]] for r in accepted]).reshape(-1, 4, 4), femur_frame)
    return est, chain


def static_results(run, run_dir, frames_dir, femur_frame):
    """The static section: ``truth`` (errors against the simulator's truth, as errors.jsonl has them),
    ``tracker_chain`` (against the paper's tracker chain) and ``tracker_chain_vs_truth``."""
    truth = report.read_errors(Path(run_dir) / "errors.jsonl", "error")
    chain_est, chain = static_chain_errors(run_dir, frames_dir, femur_frame)
    return {"truth": report.error_summary(truth), "tracker_chain": report.error_summary(chain_est),
            "tracker_chain_vs_truth": report.error_summary(chain, report.ERROR_KEYS[:2]),
            "accepted": int(run["accepted"]), "frames": int(run["n_frames"])}, truth, chain_est


def motion_results(run, run_dir, motion_seed):
    """A motion's section: the demo's motion summary, its frames and pacing, throughput and latency."""
    from mreg import demo

    return dict(demo.motion_summary(run, run_dir), motion_seed=int(motion_seed),
                frames=int(run["n_frames"] + run["frames_dropped_by_pacing"]), frames_processed=int(run["n_frames"]),
                throughput_hz=run["throughput_hz"], latency_ms_median=(run["latency_ms"] or {}).get("median"))


def _paper_cell(p):
    return "—" if p is None else f"{p['mean']:.2f} ± {p['sd']:.2f}"


STATIC_TRUTHS = ("truth", "tracker_chain")  # the static errors' two ground truths


def static_table(st):
    """Markdown: Table 4, the paper's figures beside mreg's against both ground truths."""
    lines = ["| Table 4 (static) | paper (cadaver, vs its tracker chain) | mreg vs the simulator's truth | 95 % CI | "
             "mreg vs the tracker chain | 95 % CI | target (vs the truth) |", "|---" * 7 + "|"]
    for k in report.ERROR_KEYS:
        p = report.PAPER["static"][k]
        cells = [f"{report.summary_cell(st[name].get(k))} | {report.ci_cell(st[name].get(k))}" for name in STATIC_TRUTHS]
        lines.append(f"| {report.LABELS[k]} | {_paper_cell(p)} [{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}] | "
                     f"{' | '.join(cells)} | {report.target_cell('static', k, st['truth'].get(k))} |")
    ch = st["tracker_chain_vs_truth"]
    lines.append(f"| tracker chain vs the simulator's truth (every frame): translation (mm) / rotation (°) | — | "
                 f"{report.summary_cell(ch['translation_mm'])} mm / {report.summary_cell(ch['rotation_deg'])}° | "
                 f"{report.ci_cell(ch['translation_mm'])} | | | |")
    return lines


def dynamic_table(dy):
    """Markdown: Table 5, per motion as delivered, the paper's per-motion figures beside mreg's."""
    paper = report.PAPER["dynamic"]
    lines = ["| Table 5 (dynamic, as delivered) | motion seed | paper: translation (mm) | mreg: translation (mm) | "
             "paper: rotation (°) | mreg: rotation (°) | frames processed / offered | frames without pose | "
             "target (translation / rotation) |", "|---" * 9 + "|"]
    for k, (name, m) in enumerate(dy.items()):
        pt, pr = (paper[key][k] if k < len(paper[key]) else None for key in ("translation_mm", "rotation_deg"))
        lines.append(f"| {name.replace('_', ' ')} | {m['motion_seed']} | {_paper_cell(pt)} | "
                     f"{report.summary_cell(m['translation_mm'])} | {_paper_cell(pr)} | "
                     f"{report.summary_cell(m['rotation_deg'])} | {m['frames_processed']} / {m['frames']} | "
                     f"{m['frames_without_pose']} | {report.target_cell('dynamic', 'translation_mm', m['translation_mm'])}; "
                     f"{report.target_cell('dynamic', 'rotation_deg', m['rotation_deg'])} |")
    return lines


def update_table(up):
    """Markdown: Table 6, the update time with the knee fixed and moving."""
    lines = ["| Table 6 (update time, ms) | paper (4-core CPU) | mreg: median | mreg: mean ± SD | frames |",
             "|---|---|---|---|---|"]
    for name in ("fixed", "moving"):
        p, s = report.PAPER["update_ms"][name], up[name]
        median = "—" if s["median"] is None else f"{s['median']:.1f}"
        lines.append(f"| knee {name} | {p['mean']:.1f} ± {p['sd']:.1f} | {median} | {report.summary_cell(s, 1)} | {s['n']} |")
    return lines


def table(res):
    """Markdown: what ran, Tables 4-6 and the figures."""
    run, st = res["run"], res["static"]
    head = [f"# The paper's experiments on the digital twin (femur `{run['femur']}`)", "",
            f"Stage 1: {st['frames']} static frames at {run['static_poses']} camera positions, {st['accepted']} "
            f"registrations accepted. Stage 2: {len(res['dynamic'])} hand-held motions of {run['dynamic_s']:g} s at 30 Hz, "
            f"offered in real time. Shipped models, no training; {res['seconds']:.0f} s on {run['device']}. Wrong poses "
            f"accepted (> 5 mm or 5°): {res['false_accepts']}.", "",
            "The paper's static figures are against its optical tracker chain (marker + hand-eye calibration); mreg's "
            "are given against the simulator's truth and against the same chain on the twin (its calibrated hand-eye "
            "transform, measured marker poses and the femur marker's mount), whose own error from the truth is the "
            "last row. Dynamic errors are those of the pose as delivered against the truth at delivery time.", ""]
    figs = ["", "![static errors against the simulator's truth](static_errors.png)", "",
            "![static errors against the tracker chain](static_errors_tracker_chain.png)", ""]
    figs += [f"![{name}: error of the delivered pose](dynamic_error_{name}.png)\n" for name in res["dynamic"]]
    return "\n".join(head + static_table(st) + [""] + dynamic_table(res["dynamic"]) + [""]
                     + update_table(res["update_ms"]) + figs) + "\n"


def main(cfg, out_dir):
    from mreg import demo
    from mreg.tracking.setup import load_model_for

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    demo_cfg = cfg.demo.copy_and_resolve_references()
    sims = sequence_configs(demo_cfg, tuple(cfg.motions))
    names = tuple(sims)
    runs, knee = demo.track_sequences(demo_cfg, out_dir, names, sims=sims)  # each run starts from acquisition
    femur_frame = load_model_for(demo_cfg.track, knee).frame
    frames_static = demo.rendered(sims["static"], demo_cfg.cache_dir, out_dir / "frames_static")
    static, truth_errors, chain_errors = static_results(runs["static"], out_dir / "static", frames_static, femur_frame)
    dynamic = {name: motion_results(runs[name], out_dir / name, sims[name].hand_held.motion_seed) for name in names[1:]}
    moving = [u for name in names[1:] for u in demo.update_times_ms(out_dir / name / "poses.jsonl")]
    res = {"static": static, "dynamic": dynamic,
           "update_ms": {"fixed": report.summary(demo.update_times_ms(out_dir / "static" / "poses.jsonl")),
                         "moving": report.summary(moving)},
           "false_accepts": int(sum(run["false_accepts"] for run in runs.values())),
           "run": {"static_poses": int(demo_cfg.static.n_poses), "frames_per_pose": int(demo_cfg.static.frames_per_pose),
                   "dynamic_s": float(demo_cfg.dynamic.duration_s), "femur": knee.femur_source.instance,
                   "femur_mesh": knee.femur_source.path,
                   "device": demo.device_description()},
           "files": {name: f"{name}/errors.jsonl" for name in names}}
    report.plot_static(truth_errors, out_dir / "static_errors.png", "static errors against the simulator's truth")
    report.plot_static(chain_errors, out_dir / "static_errors_tracker_chain.png",
                       "static errors against the tracker chain (marker + hand-eye calibration)")
    for name in names[1:]:
        report.plot_dynamic(report.read_errors(out_dir / name / "errors.jsonl", "error_delivered"),
                            out_dir / f"dynamic_error_{name}.png", f"{name.replace('_', ' ')} (motion seed "
                            f"{dynamic[name]['motion_seed']}): error of the pose as delivered (latency counts)")
    res["seconds"] = round(time.perf_counter() - t0, 1)
    write_markdown(table(res), out_dir, docs_path=cfg.docs_path)
    print(table(res))
    return res


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
