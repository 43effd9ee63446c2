"""Quality of the automatic labels against the simulator's ground truth (paper section II-A).

    python experiments/labelling_quality.py --out DIR [--config.n_sessions=10 --config.poses_per_session=20]
        [--config.sweep=False] [--config.ceilings=False] [--config.labelling.KEY=VALUE ...]

Renders sessions x poses frames (default 200) once, then labels every frame with the
hand-eye calibration perturbed by increasing errors, with and without the ICP
correction. Each frame is the first of a still burst of ``labelling.average_frames``
(``capture.capture_burst``, as ``mreg make-dataset`` captures): the labeller runs on the burst's
mean point map, every IoU is the first frame's (its valid pixels, its ground truth); the
previous single-frame labeller (``SINGLE_FRAME`` gates on the first frame alone) is reported
on the same frames. The labeller's settings are the dataset config's ``labelling`` block (the ICP
prior, the calibration's expected error, is each level's, not below the default;
``--config.labelling.KEY=VALUE`` overrides them); at the default calibration every frame is also labelled with the
earlier fixed-gate test (``PLAIN_TEST``: 0.5 mm gate, 5 px window, no detrending, clean-up
or colour refinement) for a comparison on the same frames, and the depth test's label is
reported before and after the colour refinement (``refine_with_colour`` with the config's
``colour_*`` keys and the depth test's per-pixel vote, whether or not ``colour_refine`` is on), same frames, with the
refinement's time per frame.

Ceilings (default calibration, same frames): the same per-pixel test run against the femur
model's exact surface at the frame's true pose (``label_from_mesh``: no probe-scan gaps, no
alignment error, so what it misses is the depth noise's doing; also after the colour
refinement), both labellers again on the frame rendered without depth noise (same scene,
pose and seed), and on that noise-free frame the pixels within 0.2 mm of the model
(``GEOMETRIC_ORACLE``: how far the ground truth itself is a matter of geometry). Writes
DIR/results.json, DIR/config.json, DIR/table.md and DIR/labelling_quality.png. ``sweep = False``
skips the calibration-error sweep, ``ceilings = False`` the ceilings (quicker runs while iterating).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main

CONFIG = Path(__file__).parent / "configs" / "labelling_quality.py"

ERRORS = [(0.0, 0.0), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0)]  # (deg, mm)
GEOMETRIC_ORACLE = dict(outside_mm=0.2, inside_mm=0.2, min_normal_cos=0.0, smooth_px=1, noise_mm_at_500=0.0, detrend=False,
                        fill_outside_mm=None, min_component_px=0)
PLAIN_TEST = dict(smooth_px=5, noise_mm_at_500=0.0, detrend=False, fill_outside_mm=None, min_component_px=0,
                  colour_refine=False)
SINGLE_FRAME = dict(outside_mm=0.5, noise_mm_at_500=0.45, smooth_px=7)  # the previous default gates, for one frame


def labeller_settings(cfg):
    """(auto_label keywords without ``icp``, refine_with_colour keywords, the per-pixel gates) of the config's labelling block."""
    from mreg.data.labelling import COLOUR_KEYS, GATE_KEYS, label_kwargs

    lab = {k: v for k, v in label_kwargs(cfg.labelling).items() if k != "icp"}
    # the colour refinement's keywords (refine_with_colour's names), applied to the depth-only label
    colour = {k[len("colour_"):]: lab[k] for k in COLOUR_KEYS[1:] if k in lab}
    gates = {k: lab[k] for k in GATE_KEYS if k in lab}
    return lab, colour, gates


def empty_tallies():
    """The per-frame IoU lists (and sweep failure counts) that ``label_frame`` appends to."""
    iou = {(e, icp): [] for e in range(len(ERRORS)) for icp in (False, True)}
    return {"depth_only_iou": [], "refined_iou": [], "refine_s": [], "default_iou": [], "plain_iou": [], "single_iou": [],
            "iou": iou, "failures": {k: 0 for k in iou},
            "ceiling": {"model_true_pose": [], "model_true_pose_colour_refined": [], "noise_free_depth": [],
                        "noise_free_model_true_pose": [], "noise_free_geometric_oracle": []}}


def session_setup(cfg, s):
    """(bench, camera poses, raycaster, noise-free bench, the perturbed calibrations of ERRORS) of session s."""
    from mreg.data.make import session_plan
    from mreg.sim import capture, motion, optical_tracker
    from mreg.sim.leg import leg_axes

    seed = int(cfg.seed)
    flexion, exposure = session_plan(cfg, s)
    b = capture.make_bench(cfg, s, flexion_deg=flexion, exposure=exposure)
    axes = leg_axes(b.knee)
    rng = np.random.default_rng([seed, s])
    poses = motion.static_protocol(int(cfg.poses_per_session), 1, b.knee.femur_frame.distal_centre, rng=rng,
                                   distance_range_mm=tuple(cfg.distance_mm), cone_deg=float(cfg.cone_deg),
                                   up_world=axes.up, image_up_world=axes.thigh_up)
    rc = capture.raycaster_for(b, np.eye(4))
    clean_noise = b.noise_cfg.copy_and_resolve_references()
    clean_noise.enabled = False
    b_clean = dataclasses.replace(b, noise_cfg=clean_noise)
    # one error direction per session, scaled to each level
    calibs = [optical_tracker.perturb_calibration(b.T_camMarker_cam, d, t, np.random.default_rng([seed, s, 5])) for d, t in ERRORS]
    return b, poses, rc, b_clean, calibs


def label_frame(cfg, settings, s, i, pose, b, rc, b_clean, calibs, tallies):
    """Label one view's burst every way the config asks for; append each IoU to ``tallies``."""
    from mreg.data.labelling import LabellingError, auto_label, averaged_frame, label_from_mesh, mask_iou, refine_with_colour
    from mreg.sim import capture

    lab, colour, gates = settings
    seed, n_avg = int(cfg.seed), int(cfg.labelling.average_frames)
    ceiling = tallies["ceiling"]
    # the camera held still for n_avg frames; the labeller runs on their mean point map, and
    # every IoU is the first frame's (its valid pixels, its ground truth)
    frames = capture.capture_burst(b, pose["T_world_cam"], np.eye(4), n_avg, rng=np.random.default_rng([seed, s, i]),
                                   raycaster=rc)
    f, fl = frames[0], averaged_frame(frames, float(cfg.labelling.average_min_fraction))
    gt = f["label"] == 1
    f_clean = capture.capture_frame(b_clean, pose["T_world_cam"], np.eye(4), rng=np.random.default_rng([seed, s, i]),
                                    raycaster=rc)
    try:  # the depth test's label and the colour refinement of it, same frame
        depth = auto_label(fl, b.probe_points_femurMarker, b.T_camMarker_cam_calibrated, **dict(lab, colour_refine=False))
        m = depth.mask & f["valid"]
        t0 = time.perf_counter()
        m_colour = refine_with_colour(f["rgb"], fl["valid"], m, depth_vote=depth.depth_vote, **colour) & f["valid"]
        tallies["refine_s"].append(time.perf_counter() - t0)
        tallies["depth_only_iou"].append(mask_iou(m, gt, f["valid"]))
        tallies["refined_iou"].append(mask_iou(m_colour, gt, f["valid"]))
        # the labeller as configured is one of the two (auto_label refuses an empty mask)
        m_default = m_colour if lab.get("colour_refine") else m
        if m_default.any():
            tallies["default_iou"].append(mask_iou(m_default, gt, f["valid"]))
    except LabellingError:
        pass
    fem = b.knee.meshes["femur"]
    for name, fr, g in (() if not cfg.ceilings else
                        (("model_true_pose", fl, gates), ("noise_free_model_true_pose", f_clean, gates),
                         ("noise_free_geometric_oracle", f_clean, GEOMETRIC_ORACLE))):
        m, vote = label_from_mesh(fr["xyz"], fr["valid"], fem.vertices, fem.triangles, fr["T_cam_femur"],
                                  float(lab["label_distance_mm"]), return_vote=True, **g)
        ceiling[name].append(mask_iou(m, f["label"] == 1, fr["valid"] & f["valid"]))
        if name == "model_true_pose":
            m_colour = refine_with_colour(fr["rgb"], fr["valid"], m, depth_vote=vote, **colour)
            ceiling["model_true_pose_colour_refined"].append(mask_iou(m_colour, gt, f["valid"]))
    # single-frame baselines (the sample's own frame): the earlier fixed-gate test and the
    # previous default gates
    runs = [(tallies["plain_iou"], dict(lab, **PLAIN_TEST), f), (tallies["single_iou"], dict(lab, **SINGLE_FRAME), f)]
    if cfg.ceilings:
        runs.append((ceiling["noise_free_depth"], lab, f_clean))
    for out_list, kw, fr in runs:
        try:
            out_list.append(mask_iou(auto_label(fr, b.probe_points_femurMarker, b.T_camMarker_cam_calibrated, **kw).mask,
                                     fr["label"] == 1, fr["valid"]))
        except LabellingError:
            pass
    for e, T_cal in enumerate(calibs if cfg.sweep else []):
        for icp in (False, True):
            try:
                # the lab knows its calibration's expected error: the ICP prior is the level's (not below the default)
                kw = dict(lab, prior_rot_deg=max(ERRORS[e][0], lab["prior_rot_deg"]),
                          prior_trans_mm=max(ERRORS[e][1], lab["prior_trans_mm"]))
                m = auto_label(fl, b.probe_points_femurMarker, T_cal, icp=icp, **kw).mask & f["valid"]
                tallies["iou"][(e, icp)].append(mask_iou(m, gt, f["valid"]))
            except LabellingError:
                tallies["failures"][(e, icp)] += 1
                tallies["iou"][(e, icp)].append(0.0)


def summarise(cfg, settings, tallies):
    """The results dict (see the module docstring)."""
    lab, colour, _ = settings
    t = tallies
    ceiling = {k: v for k, v in t["ceiling"].items() if v}
    rows = []
    for e, (deg, mm) in enumerate(ERRORS if cfg.sweep else []):
        rows.append({"calib_rot_err_deg": deg, "calib_trans_err_mm": mm,
                     "iou_without_icp": float(np.mean(t["iou"][(e, False)])), "iou_with_icp": float(np.mean(t["iou"][(e, True)])),
                     "failures_without_icp": t["failures"][(e, False)], "failures_with_icp": t["failures"][(e, True)]})
    default_iou, plain_iou, single_iou = t["default_iou"], t["plain_iou"], t["single_iou"]
    return {"n_frames": len(default_iou), "auto_label_iou_mean_default_calibration": float(np.mean(default_iou)),
            "auto_label_iou_sd_default_calibration": float(np.std(default_iou, ddof=1)), "target": 0.95,
            "geometric_oracle": GEOMETRIC_ORACLE,
            "default_calibration_error": [float(cfg.tracker.calib_rot_err_deg), float(cfg.tracker.calib_trans_err_mm)],
            "labelling": lab, "plain_test": PLAIN_TEST, "n_frames_plain_test": len(plain_iou),
            "plain_test_iou_mean_default_calibration": float(np.mean(plain_iou)),
            "plain_test_iou_sd_default_calibration": float(np.std(plain_iou, ddof=1)),
            "average_frames": int(cfg.labelling.average_frames), "single_frame_gates": SINGLE_FRAME,
            "n_frames_single_frame": len(single_iou),
            "single_frame_iou_mean_default_calibration": float(np.mean(single_iou)) if single_iou else None,
            "single_frame_iou_sd_default_calibration": float(np.std(single_iou, ddof=1)) if len(single_iou) > 1 else None,
            "per_frame_iou_default_calibration": [float(x) for x in default_iou],
            "colour_refinement": _paired(t["depth_only_iou"], t["refined_iou"], t["refine_s"], colour),
            "ceilings": {k: {"iou_mean": float(np.mean(v)), "iou_sd": float(np.std(v, ddof=1)), "n_frames": len(v)}
                         for k, v in ceiling.items()},
            "by_calibration_error": rows}


def table(res):
    """DIR/table.md: the colour refinement, the calibration-error sweep and the ceilings."""
    cr, rows, n_avg = res["colour_refinement"], res["by_calibration_error"], res["average_frames"]
    lines = [f"default calibration, {cr['n_frames']} frames (same frames): depth test only "
             f"{cr['depth_only_iou_mean']:.3f} ± {cr['depth_only_iou_sd']:.3f}, after the colour refinement "
             f"{cr['refined_iou_mean']:.3f} ± {cr['refined_iou_sd']:.3f} (paired gain {cr['gain_mean']:+.3f} ± "
             f"{cr['gain_sd']:.3f}; better in {cr['n_better']}, worse in {cr['n_worse']} frames by > 0.001); "
             f"refinement {1e3 * cr['refine_s_mean']:.0f} ms per frame", ""]
    if rows:
        lines += ["| calibration error | IoU without ICP | IoU with ICP |", "|---|---|---|"]
        lines += [f"| {r['calib_rot_err_deg']}° / {r['calib_trans_err_mm']} mm | {r['iou_without_icp']:.3f} | {r['iou_with_icp']:.3f} |"
                  for r in rows]
        lines += [""]
    lines += [f"default calibration ({res['default_calibration_error'][0]}° / {res['default_calibration_error'][1]} mm), "
              f"{res['n_frames']} frames: IoU {res['auto_label_iou_mean_default_calibration']:.3f} ± "
              f"{res['auto_label_iou_sd_default_calibration']:.3f}; earlier fixed-gate test on the same frames "
              f"{res['plain_test_iou_mean_default_calibration']:.3f} ± {res['plain_test_iou_sd_default_calibration']:.3f}; "
              f"the labeller on the first frame alone (gates {SINGLE_FRAME}) "
              f"{res['single_frame_iou_mean_default_calibration']:.3f} ± {res['single_frame_iou_sd_default_calibration']:.3f}"
              f" (the labeller above: mean point map of {n_avg} frames)",
              "", "| ceiling (default calibration, same frames) | IoU |", "|---|---|",
              f"| the labeller, as above | {res['auto_label_iou_mean_default_calibration']:.3f} |"]
    names = {"model_true_pose": "same test against the femur model at its true pose",
             "model_true_pose_colour_refined": "the same, after the colour refinement",
             "noise_free_depth": "the labeller on noise-free depth",
             "noise_free_model_true_pose": "femur model at its true pose, noise-free depth",
             "noise_free_geometric_oracle": "noise-free depth, pixels within 0.2 mm of the true model"}
    lines += [f"| {names[k]} | {v['iou_mean']:.3f} ± {v['iou_sd']:.3f} |" for k, v in res["ceilings"].items()]
    return "\n".join(lines) + "\n"


def plot(rows, path):
    """IoU against the hand-eye calibration error, with and without the ICP correction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["calib_rot_err_deg"] for r in rows]
    plt.figure(figsize=(5, 3.5))
    plt.plot(x, [r["iou_without_icp"] for r in rows], "o-", label="eq. 1 only")
    plt.plot(x, [r["iou_with_icp"] for r in rows], "s-", label="eq. 1 + ICP")
    plt.xlabel("hand-eye calibration error (deg; mm = 2x)")
    plt.ylabel("auto-label IoU vs ground truth")
    plt.ylim(0, 1)
    plt.grid(alpha=0.3)
    plt.legend()
    plt.tight_layout()
    plt.savefig(path, dpi=120)
    plt.close()


def main(cfg, out_dir):
    from tqdm import tqdm

    out = Path(out_dir)
    settings = labeller_settings(cfg)
    tallies = empty_tallies()
    bar = tqdm(total=int(cfg.n_sessions) * int(cfg.poses_per_session), desc="labelling quality", unit="frame")
    for s in range(int(cfg.n_sessions)):
        b, poses, rc, b_clean, calibs = session_setup(cfg, s)
        for i, pose in enumerate(poses):
            label_frame(cfg, settings, s, i, pose, b, rc, b_clean, calibs, tallies)
            bar.update(1)
    bar.close()
    res = summarise(cfg, settings, tallies)
    (out / "table.md").write_text(table(res))
    if res["by_calibration_error"]:
        plot(res["by_calibration_error"], out / "labelling_quality.png")
    print(json.dumps(res, indent=2))
    return res


def _paired(depth_only, refined, seconds, colour):
    """Summary (dict) of per-frame IoUs before / after the colour refinement on the same frames."""
    a, b = np.asarray(depth_only, float), np.asarray(refined, float)
    sd = lambda x: float(np.std(x, ddof=1)) if len(x) > 1 else float("nan")  # noqa: E731
    return {"n_frames": len(a), "settings": colour,
            "depth_only_iou_mean": float(np.mean(a)), "depth_only_iou_sd": sd(a),
            "refined_iou_mean": float(np.mean(b)), "refined_iou_sd": sd(b),
            "gain_mean": float(np.mean(b - a)), "gain_sd": sd(b - a),
            "n_better": int(np.sum(b > a + 1e-3)), "n_worse": int(np.sum(b < a - 1e-3)),
            "refine_s_mean": float(np.mean(seconds)), "refine_s_max": float(np.max(seconds)),
            "per_frame_depth_only_iou": [float(x) for x in a], "per_frame_refined_iou": [float(x) for x in b]}


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
