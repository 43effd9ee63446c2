"""Ablations: the demo's bench tracked end to end with one choice of the pipeline or the twin changed.

    mreg experiment ablations --out DIR [--config.variants.NAME=...] [--config.docs_path=docs/ablations_table.md]

Each variant (experiments/configs/ablations.py) overrides the demo config and runs its static
and / or dynamic sequence exactly as `mreg demo` does (mreg.demo.track_sequences): the static
figure is the accepted registrations' error at each frame's time, the dynamic one the error of the
pose as delivered. Pipeline variants track the default's rendered frames, so they differ from the
default only by the pipeline. The default's static errors are also binned by the true camera
distance to the distal femur centre. Writes DIR/results.json (per variant: the demo's summaries),
DIR/ablations.png, DIR/distance.png and DIR/table.md (also to ``docs_path`` when set).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mreg.cli import script_main
from mreg.report import write_markdown

CONFIG = Path(__file__).parent / "configs" / "ablations.py"


def run_variant(demo_cfg, sequences, out_dir):
    """The variant's sequences rendered (cached), tracked and summarised as the demo does."""
    from mreg import demo

    runs, _ = demo.track_sequences(demo_cfg, out_dir, tuple(sequences))
    return demo.sequence_results(runs, out_dir)


def static_errors_by_distance(demo_cfg, run_dir, bins_mm):
    """The static run's per-frame errors (accepted frames) grouped by the true distance from the camera
    to the distal femur centre: [{lo_mm, hi_mm, n, translation_mm, rotation_deg, accepted_fraction}]."""
    from mreg import demo
    from mreg.geometry import se3_np
    from mreg.io.frames import load_frame
    from mreg.sim.capture import make_bench
    from mreg.tracking.setup import load_model_for

    sim = demo.sequence_config(demo_cfg, "static")
    frames_dir = demo.rendered(sim, demo_cfg.cache_dir, Path(run_dir) / "frames_static")
    centre = load_model_for(demo_cfg.track, make_bench(sim, 0).knee).distal_centre
    distance = {int(p.stem): float(np.linalg.norm(se3_np.transform_points(load_frame(p)["T_cam_femur"], centre)))
                for p in sorted(Path(frames_dir).glob("*.npz"))}
    rows = [json.loads(line) for line in (Path(run_dir) / "static" / "errors.jsonl").read_text().splitlines()]
    out = []
    for lo, hi in zip(bins_mm[:-1], bins_mm[1:]):
        inside = [r for r in rows if lo <= distance[r["index"]] < hi]
        ok = [r["error"] for r in inside if r["accepted"] and r["error"] is not None]
        out.append({"lo_mm": lo, "hi_mm": hi, "n": len(inside), "accepted_fraction": len(ok) / max(len(inside), 1),
                    "translation_mm": float(np.mean([e["translation_mm"] for e in ok])) if ok else None,
                    "rotation_deg": float(np.mean([e["rotation_deg"] for e in ok])) if ok else None})
    return out


def _cell(section, key, nd=2):
    if section is None:
        return ""
    s = section.get(key)
    return "none accepted" if s is None or s["mean"] is None else f"{s['mean']:.{nd}f} ± {s['sd']:.{nd}f}"


def table(results):
    """Markdown: per variant, the static and dynamic errors, acceptance, wrong accepts and update time."""
    lines = ["| variant | static: translation (mm) | static: rotation (°) | static: accepted | "
             "dynamic, delivered: translation (mm) | dynamic: rotation (°) | dynamic: frames without pose | "
             "wrong accepts | update (ms, median) |", "|---" * 9 + "|"]
    for name, v in results["variants"].items():
        st, dy = v.get("static"), v.get("dynamic")
        acc = f"{st['accepted']} of {st['frames']}" if st else ""
        lines.append(f"| {name} | {_cell(st, 'translation_mm')} | {_cell(st, 'rotation_deg')} | {acc} | "
                     f"{_cell(dy, 'translation_mm')} | {_cell(dy, 'rotation_deg')} | "
                     f"{dy['frames_without_pose'] if dy else ''} | {v['false_accepts']} | "
                     f"{v['update_ms']['median']:.0f} |")
    lines += ["", "Static errors of the default by camera distance (true distance to the distal femur centre):", "",
              "| distance (mm) | frames | accepted | translation (mm) | rotation (°) |", "|---|---|---|---|---|"]
    for b in results["distance"]:
        t = "—" if b["translation_mm"] is None else f"{b['translation_mm']:.2f}"
        r = "—" if b["rotation_deg"] is None else f"{b['rotation_deg']:.2f}"
        lines.append(f"| {b['lo_mm']:.0f}–{b['hi_mm']:.0f} | {b['n']} | {100 * b['accepted_fraction']:.0f} % | {t} | {r} |")
    return "\n".join(lines) + "\n"


def plot(results, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, section in zip(axes, ("static", "dynamic")):
        names = [n for n, v in results["variants"].items() if v.get(section)]
        for k, (key, colour) in enumerate((("translation_mm", "tab:blue"), ("rotation_deg", "tab:orange"))):
            means = [results["variants"][n][section][key]["mean"] for n in names]
            sds = [results["variants"][n][section][key]["sd"] for n in names]
            x = np.arange(len(names)) + (k - 0.5) * 0.38
            ax.bar(x, [np.nan if m is None else m for m in means], 0.38, color=colour,
                   yerr=[0 if s is None else s for s in sds], capsize=2, label=key.replace("_", " (") + ")")
        ax.set_xticks(np.arange(len(names)), [n.replace("_", "\n") for n in names], fontsize=7)
        ax.set_title(f"{section}{' (as delivered)' if section == 'dynamic' else ''}: mean ± SD", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(Path(out_dir) / "ablations.png", dpi=120)
    plt.close(fig)

    bins = results["distance"]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    mid = [(b["lo_mm"] + b["hi_mm"]) / 2 for b in bins]
    ax.plot(mid, [np.nan if b["translation_mm"] is None else b["translation_mm"] for b in bins], "o-", label="translation (mm)")
    ax.plot(mid, [np.nan if b["rotation_deg"] is None else b["rotation_deg"] for b in bins], "s-", label="rotation (°)")
    ax.set_xlabel("camera to distal femur centre (mm)")
    ax.set_title("default: static error by distance", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(out_dir) / "distance.png", dpi=120)
    plt.close(fig)


def main(cfg, out_dir):
    from mreg.config import apply_overrides

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    results = {"variants": {}}
    names = sorted(cfg.variants, key=lambda n: (n != "default", n))  # the default first: the others compare with it
    for name in tqdm(names, desc="variants"):
        overrides, sequences = cfg.variants[name]
        demo_cfg = cfg.demo.copy_and_resolve_references()
        apply_overrides(demo_cfg, list(overrides))
        results["variants"][name] = run_variant(demo_cfg, sequences, out_dir / name)
        if name == "default" and "static" in sequences:
            results["distance"] = static_errors_by_distance(demo_cfg, out_dir / name, tuple(cfg.distance_bins_mm))
    results.setdefault("distance", [])
    plot(results, out_dir)
    write_markdown(table(results), out_dir, docs_path=cfg.docs_path)
    results["seconds"] = round(time.perf_counter() - t0, 1)
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
