"""The paper's figures and mreg's side by side: tables, plots and the report folder of an experiment run.

Pure functions of a results dict (``mreg demo``'s results.json) and the per-frame error files
next to it, so ``mreg report DIR`` rebuilds DIR/report.md and its figures from what a run wrote.

Paper: Liu, Rodriguez y Baena et al., IEEE Access 2020, a cadaveric knee and a D415. Figures
are mean and standard deviation (and the 95 % confidence interval where it gives one).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PAPER = {
    "static": {  # Table 4, stage 1: the camera at many positions about a fixed knee
        "translation_mm": {"mean": 2.74, "sd": 1.13, "ci95": (2.69, 2.79)},
        "rotation_deg": {"mean": 6.66, "sd": 3.07, "ci95": (6.52, 6.79)},
        "coronal_deg": {"mean": 2.09, "sd": 1.50, "ci95": (2.02, 2.15)},  # + varus
        "sagittal_deg": {"mean": -3.50, "sd": 2.72, "ci95": (-3.62, -3.38)},  # + flexion
        "transverse_deg": {"mean": -4.33, "sd": 2.97, "ci95": (-4.46, -4.20)},  # + retroversion
    },
    "dynamic": {  # Table 5, stage 2: three hand-held motions of 40-50 s
        "translation_mm": [{"mean": 10.87, "sd": 5.14}, {"mean": 12.56, "sd": 6.98}, {"mean": 12.12, "sd": 8.28}],
        "rotation_deg": [{"mean": 9.14, "sd": 4.46}, {"mean": 6.89, "sd": 4.39}, {"mean": 8.12, "sd": 7.24}],
    },
    "update_ms": {"fixed": {"mean": 187.8, "sd": 14.0}, "moving": {"mean": 182.7, "sd": 13.7}},  # Table 6, 4-core CPU
}

# mreg's targets on the digital twin (static and dynamic means; dynamic as delivered)
TARGETS = {"static": {"translation_mm": 1.0, "rotation_deg": 1.0}, "dynamic": {"translation_mm": 1.5, "rotation_deg": 1.5}}

ERROR_KEYS = ("translation_mm", "rotation_deg", "coronal_deg", "sagittal_deg", "transverse_deg")
LABELS = {"translation_mm": "3D translational error (mm)", "rotation_deg": "3D rotational error (°)",
          "coronal_deg": "rotational error, coronal plane (°, + varus)",
          "sagittal_deg": "rotational error, sagittal plane (°, + flexion)",
          "transverse_deg": "rotational error, transverse plane (°, + retroversion)"}


def summary(values):
    """mean, sd (ddof 1), 95 % confidence interval of the mean (normal), median, p95 of |x|, n; without
    values every figure is None and n is 0."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], np.float64)
    if x.size == 0:
        return {"mean": None, "sd": None, "ci95": None, "median": None, "p95_abs": None, "n": 0}
    sd = float(x.std(ddof=1)) if x.size > 1 else 0.0
    half = 1.96 * sd / np.sqrt(x.size)
    mean = float(x.mean())
    return {"mean": mean, "sd": sd, "ci95": [mean - half, mean + half], "median": float(np.median(x)),
            "p95_abs": float(np.percentile(np.abs(x), 95)), "n": int(x.size)}


def read_errors(path, which):
    """Per-frame error dicts (``which``: "error" at the frame's time, "error_delivered" at delivery) of an errors.jsonl,
    with the frame's time; frames without one are left out."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    out = []
    for r in rows:
        e = r.get(which)
        if e is None or (which == "error" and not r.get("accepted")):
            continue
        out.append(dict(e, timestamp_s=r["timestamp_s"]))
    return out


def error_summary(errors, keys=ERROR_KEYS):
    return {k: summary([e[k] for e in errors if k in e]) for k in keys}


def summary_cell(s, nd=2):
    """A table cell of a ``summary``: "mean ± sd" ("none accepted" without values)."""
    return "none accepted" if s is None or s["mean"] is None else f"{s['mean']:.{nd}f} ± {s['sd']:.{nd}f}"


def ci_cell(s, nd=2):
    """A table cell of a ``summary``'s 95 % confidence interval ("—" without one)."""
    return "—" if s is None or s["ci95"] is None else f"[{s['ci95'][0]:.{nd}f}, {s['ci95'][1]:.{nd}f}]"


def target_cell(section, key, s):
    """A table cell of mreg's target (``TARGETS[section][key]``) for a ``summary``: met, or missed by how much."""
    t = TARGETS.get(section, {}).get(key)
    if t is None or s is None:
        return ""
    if s["mean"] is None:
        return f"≤ {t:g}: **missed (no pose)**"
    excess = abs(s["mean"]) - t
    return f"≤ {t:g}: met" if excess <= 0 else f"≤ {t:g}: **missed by {excess:.2f}**"


def paper_table(res):
    """Markdown: the paper's Tables 4-6 beside the run's figures."""
    st, dy = res["static"], res["dynamic"]
    lines = ["| | paper (cadaver) | mreg (twin) | 95 % CI (mreg) | target |", "|---|---|---|---|---|"]
    for k in ERROR_KEYS:
        p = PAPER["static"][k]
        lines.append(f"| static: {LABELS[k]} | {p['mean']:.2f} ± {p['sd']:.2f} | {summary_cell(st.get(k))} | {ci_cell(st.get(k))} | "
                     f"{target_cell('static', k, st.get(k))} |")
    for k in ("translation_mm", "rotation_deg"):
        p = PAPER["dynamic"][k]
        paper = ", ".join(f"{m['mean']:.2f}" for m in p)
        lines.append(f"| dynamic, as delivered: {LABELS[k]} | {paper} (motions 1-3) | {summary_cell(dy.get(k))} | "
                     f"{ci_cell(dy.get(k))} | {target_cell('dynamic', k, dy.get(k))} |")
    up = res["update_ms"]
    for name, key in (("fixed", "static"), ("moving", "dynamic")):
        p = PAPER["update_ms"][name]
        s = up.get(key)
        lines.append(f"| update time, knee {name} (ms) | {p['mean']:.1f} ± {p['sd']:.1f} (4-core CPU) | "
                     f"{summary_cell(s, 1)} | {ci_cell(s, 1)} | |")
    return "\n".join(lines)


def plot_static(errors, path, title="static registration errors"):
    """Box plots of the static errors (the paper's Fig. 7): translation, rotation and its three planes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), gridspec_kw={"width_ratios": [1, 4]})
    if not errors:
        for ax in axes:
            ax.text(0.5, 0.5, "no accepted registration", ha="center", va="center", transform=ax.transAxes)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return
    axes[0].boxplot([[e["translation_mm"] for e in errors]], widths=0.5)
    axes[0].set_xticks([1], ["translation"])
    axes[0].set_ylabel("mm")
    keys = ERROR_KEYS[1:]
    axes[1].boxplot([[e[k] for e in errors] for k in keys], widths=0.5)
    axes[1].set_xticks(range(1, len(keys) + 1), ["3D rotation", "coronal", "sagittal", "transverse"])
    axes[1].axhline(0.0, color="0.7", lw=0.8)
    axes[1].set_ylabel("degrees")
    fig.suptitle(f"{title} ({len(errors)} accepted frames)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_dynamic(errors, path, title="hand-held motion: error of the pose as delivered (latency counts)", gap_s=0.25):
    """Translation and rotation error of the delivered pose over time; the line breaks where no pose was
    delivered for more than ``gap_s`` (frames without a pose are not joined across)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([e["timestamp_s"] for e in errors], np.float64)
    t = t - (t[0] if t.size else 0.0)
    breaks = np.flatnonzero(np.diff(t) > gap_s) + 1  # a NaN before each of these samples
    fig, axes = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    for ax, k, unit in zip(axes, ("translation_mm", "rotation_deg"), ("mm", "°")):
        y = np.array([e[k] for e in errors], np.float64)
        ax.plot(np.insert(t, breaks, np.nan), np.insert(y, breaks, np.nan), lw=0.9, marker=".", ms=2.5,
                color="#3b7dd8")
        ax.set_ylabel(f"{k.split('_')[0]} ({unit})")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(res):
    """The report's text: what ran, the paper-vs-mreg table, the figures."""
    run = res.get("run", {})
    lines = ["# mreg demo: markerless femur registration on the digital twin", "",
             f"Shipped models, no training; {run.get('static_frames', '?')} static frames at "
             f"{run.get('static_poses', '?')} camera positions and {run.get('dynamic_s', '?')} s of hand-held motion "
             f"({run.get('dynamic_frames', '?')} frames at 30 Hz, offered in real time; "
             f"{run.get('dynamic_frames_processed', '?')} processed, the rest superseded by a newer frame), femur model "
             f"`{run.get('femur', '?')}`; {res.get('seconds', 0):.0f} s on {run.get('device', '?')}.", "",
             "Static errors are those of the accepted registrations against the simulator's truth at the "
             "distal femur centre; dynamic errors are those of the pose as delivered against the truth at "
             "delivery time. The paper's figures come from one cadaveric knee and its optical tracker; these "
             "come from the twin, whose fidelity bounds what they mean.", "",
             paper_table(res), "",
             f"Accepted: {res['static'].get('accepted', '?')} of {run.get('static_frames', '?')} static frames; "
             f"dynamic frames without a pose: {res['dynamic'].get('frames_without_pose', '?')}; wrong poses accepted "
             f"(> 5 mm or 5°): {res.get('false_accepts', '?')}.", "",
             "![static errors](static_errors.png)", "", "![dynamic error](dynamic_error.png)", ""]
    if res.get("overlay"):
        lines += [f"![a tracked frame]({res['overlay']})", ""]
    return "\n".join(lines)


def write_report(out_dir, res=None):
    """DIR/report.md, DIR/static_errors.png and DIR/dynamic_error.png from DIR/results.json (or ``res``) and
    the error files it names (relative to DIR). Returns the report's path."""
    out_dir = Path(out_dir)
    if res is None:
        path = out_dir / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no results to report (run `mreg demo --out {out_dir}` first)")
        res = json.loads(path.read_text())
    plot_static(read_errors(out_dir / res["files"]["static_errors"], "error"), out_dir / "static_errors.png")
    plot_dynamic(read_errors(out_dir / res["files"]["dynamic_errors"], "error_delivered"), out_dir / "dynamic_error.png")
    report = out_dir / "report.md"
    report.write_text(markdown(res))
    return report


def write_markdown(md, out_dir, name="table.md", docs_path=""):
    """Write an experiment's markdown to DIR/name and, when ``docs_path`` is set, there too."""
    Path(out_dir, name).write_text(md)
    if docs_path:
        Path(docs_path).write_text(md)

