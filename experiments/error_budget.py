"""Where the static registration error comes from: the demo's static frames with one twin effect off at a time.

    python experiments/error_budget.py --out DIR [--config.demo.static.n_poses=40 ...]

For every variant (experiments/configs/error_budget.py) the demo's static sequence is rendered and
each frame registered by the tracking ICP from the true pose, so that the initialisation and the
decision play no part, on three point sets: ``segmenter``, the crop the localiser places, weighted
by the shipped U-Net as the pipeline weights it; ``mask_crop``, the same crop with the simulator's
femur mask; ``mask_all``, every visible femur pixel (strided as the pipeline's crop). Writes
DIR/results.json (per variant and point set: mean translation at the distal centre (mm) and rotation
(deg), the segmenter's IoU in the crop), DIR/error_budget.png and DIR/table.md (also to ``docs_path``
when set).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mreg.cli import script_main
from mreg.report import write_markdown

CONFIG = Path(__file__).parent / "configs" / "error_budget.py"
POINT_SETS = ("segmenter", "mask_crop", "mask_all")


def _registered(pipe, points, weights, T_cam_femur):
    from mreg.geometry import se3_np

    return se3_np.inverse(np.asarray(pipe._register_from(points, weights, T_cam_femur).pose, np.float64))


def _error(T_est, T_true, centre):
    from mreg.geometry import se3_np

    mm = np.linalg.norm(se3_np.transform_points(T_est, centre) - se3_np.transform_points(T_true, centre))
    return float(mm), float(se3_np.rotation_angle_deg(T_est[:3, :3].T @ T_true[:3, :3]))


def point_sets(pipe, frame, record, max_points):
    """{name: (points, weights)} of one frame (see the module docstring), and the segmenter's crop IoU."""
    S = pipe.segment.crop
    roi = np.asarray(pipe.localise(frame.rgb), np.float32)
    prob, origin = pipe.segment(frame.xyz, frame.valid, frame.rgb, roi)
    prob = np.asarray(prob)
    truth = ((record["label"] == 1) & record["valid"]).astype(np.float32)
    truth_crop = truth[origin[0]:origin[0] + S, origin[1]:origin[1] + S]
    stride = int(pipe.tcfg.point_stride)
    mask = truth[::stride, ::stride].reshape(-1) > 0
    visible = frame.xyz[::stride, ::stride].reshape(-1, 3)[mask]
    idx = np.linspace(0, len(visible) - 1, min(max_points, len(visible))).astype(int) if len(visible) else []
    pts, w = np.zeros((max_points, 3), np.float32), np.zeros(max_points, np.float32)
    pts[:len(idx)], w[:len(idx)] = visible[idx], 1.0
    seg, hit = prob >= 0.5, truth_crop > 0
    iou = float((seg & hit).sum() / max((seg | hit).sum(), 1))
    return {"segmenter": pipe._points(frame, prob, origin), "mask_crop": pipe._points(frame, truth_crop, origin),
            "mask_all": (pts, w)}, iou


def measure_variant(demo_cfg, max_points, frames_dir):
    """Mean errors per point set and the mean crop IoU over the variant's static frames."""
    from mreg import demo
    from mreg.io.frames import load_frame, sensor_frame_from_record
    from mreg.sim.capture import make_bench
    from mreg.tracking import pipeline
    from mreg.tracking.setup import load_model_for

    sim = demo.sequence_config(demo_cfg, "static")
    frames_dir = demo.rendered(sim, demo_cfg.cache_dir, frames_dir)
    tcfg = demo_cfg.track.copy_and_resolve_references()
    pipe = pipeline.Pipeline.build(tcfg, load_model_for(tcfg, make_bench(sim, 0).knee))
    errors, ious = {k: [] for k in POINT_SETS}, []
    for path in sorted(Path(frames_dir).glob("*.npz")):
        record = load_frame(path)
        frame = sensor_frame_from_record(record)
        sets, iou = point_sets(pipe, frame, record, max_points)
        ious.append(iou)
        for name, (p, w) in sets.items():
            errors[name].append(_error(_registered(pipe, p, w, record["T_cam_femur"]), record["T_cam_femur"],
                                       pipe.model.distal_centre))
    out = {name: {"translation_mm": float(np.mean([e[0] for e in v])), "rotation_deg": float(np.mean([e[1] for e in v]))}
           for name, v in errors.items()}
    return out | {"crop_iou": float(np.mean(ious)), "n_frames": len(ious)}


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["variants"])
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.arange(len(names))
    for k, key in enumerate(("translation_mm", "rotation_deg")):
        for j, ps in enumerate(POINT_SETS):
            ax[k].bar(x + (j - 1) * 0.27, [results["variants"][n][ps][key] for n in names], 0.27, label=ps)
        ax[k].set_xticks(x, [n.replace("_", "\n") for n in names], fontsize=8)
        ax[k].set_ylabel({"translation_mm": "error at the distal centre (mm)", "rotation_deg": "rotation error (deg)"}[key])
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table(results):
    """The markdown table of a run's results: mm / deg per variant and point set."""
    lines = ["| twin | " + " | ".join(POINT_SETS) + " | segmenter IoU in the crop |", "|---" * (len(POINT_SETS) + 2) + "|"]
    for name, v in results["variants"].items():
        cells = [f"{v[ps]['translation_mm']:.2f} mm / {v[ps]['rotation_deg']:.2f}°" for ps in POINT_SETS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {v['crop_iou']:.3f} |")
    return "\n".join(lines) + "\n"


def main(cfg, out_dir):
    from mreg.config import apply_overrides

    t0 = time.perf_counter()
    results = {"variants": {}}
    for name in tqdm(list(cfg.variants), desc="variants"):
        demo_cfg = cfg.demo.copy_and_resolve_references()
        apply_overrides(demo_cfg, list(cfg.variants[name]))
        results["variants"][name] = measure_variant(demo_cfg, int(cfg.max_points), Path(out_dir) / f"frames_{name}")
    plot(results, Path(out_dir) / "error_budget.png")
    write_markdown(table(results), out_dir, docs_path=cfg.docs_path)
    results["seconds"] = round(time.perf_counter() - t0, 1)
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
