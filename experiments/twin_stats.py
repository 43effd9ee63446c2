"""The digital twin's measurable statistics, each beside its target (data_specs/twin.md).

    python experiments/twin_stats.py --out DIR [--config.n_sessions=24 ...]

Fresh sessions drawn exactly as `mreg make-dataset` draws them (``data.make.session_views``),
one frame per camera view. Per frame: the colour jump across the femur's edge over the jump
inside it, the femur's share of the square crop about its image centre, the centre's offset from
the image centre, the femur's valid-depth fraction. Per session: which femur and which depth
unit were drawn, and the unit's bias RMS at ``bias_depth_mm``. Writes DIR/results.json,
DIR/config.json, DIR/twin_stats.png (histograms) and, with ``docs_path``, the markdown table.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.io.frames import LABELS

FEMUR = LABELS["femur"]

# target of each key (data_specs/twin.md): (low, high), None = open side
TARGETS = {
    "n_femurs": (4, None),
    "n_devices": (10, None),
    "colour_edge_ratio": (None, 3.0),
    "femur_crop_share_mean": (0.05, 0.10),
    "femur_centre_spread_px": (80.0, None),
    "femur_valid_fraction_p10": (None, 0.65),
    "femur_valid_fraction_p90": (0.90, None),
    "bias_rms_mm_p10": (None, 0.8),
    "bias_rms_mm_p90": (1.5, None),
}


def colour_edge_ratio(rgb, label):
    """Median colour jump (RGB L2, neighbouring pixels) across the femur's label edge over the median inside it.

    NaN where the frame has no femur edge or no femur pixel pair. 1 means the edge is
    invisible in colour; a large value means colour alone outlines the femur.
    """
    rgb = np.asarray(rgb, np.float32)
    femur = np.asarray(label) == FEMUR
    across, inside = [], []
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        jump = np.linalg.norm(rgb[tuple(a)] - rgb[tuple(b)], axis=-1)
        fa, fb = femur[tuple(a)], femur[tuple(b)]
        across.append(jump[fa != fb])
        inside.append(jump[fa & fb])
    across, inside = np.concatenate(across), np.concatenate(inside)
    if not across.size or not inside.size:
        return float("nan")
    return float(np.median(across) / max(float(np.median(inside)), 1e-6))


def femur_centre_px(label):
    """(row, col) mean of the femur's pixels, or None."""
    rows, cols = np.nonzero(np.asarray(label) == FEMUR)
    return None if rows.size == 0 else np.array([rows.mean(), cols.mean()])


def femur_crop_share(label, centre_rc, size):
    """Share of the size x size window about centre_rc (clipped to the image) that is femur."""
    label = np.asarray(label)
    r0 = int(round(centre_rc[0])) - size // 2
    c0 = int(round(centre_rc[1])) - size // 2
    window = label[max(r0, 0):max(r0 + size, 0), max(c0, 0):max(c0 + size, 0)]
    return float((window == FEMUR).sum() / (size * size))


def device_of(bench, depth_mm):
    """(unit id, bias-field RMS at ``depth_mm``) of a bench's D415 (its drawn unit, or the config's single one)."""
    from mreg.sim import d415_device
    from mreg.sim.d415_noise import bias_field_mm

    if bench.device is not None:
        return int(bench.device.unit_id), float(d415_device.bias_rms_mm_at(bench.device, depth_mm))
    cam, noise = bench.cam, bench.noise_cfg
    field = bias_field_mm(cam.depth.height, cam.depth.width, noise)
    rms = float(np.sqrt(np.mean(np.square(field, dtype=np.float64))))
    return int(noise.device_seed), rms * (depth_mm / float(noise.bias_ref_depth_mm)) ** 2


def femur_of(bench):
    """A name for the femur instance of a bench (mesh and deformation)."""
    return bench.knee.femur_source.instance


def measure(cfg, out_dir):
    from tqdm import tqdm

    from mreg.data.make import session_views
    from mreg.sim.capture import capture_frame, raycaster_for

    t0 = time.perf_counter()
    frames, sessions = [], []
    for session in tqdm(range(int(cfg.n_sessions)), desc="twin-stats", unit="session"):
        bench, poses = session_views(cfg, session)
        unit, bias_rms = device_of(bench, float(cfg.bias_depth_mm))
        sessions.append({"session": session, "femur": femur_of(bench), "device": unit, "bias_rms_mm": bias_rms})
        rc = raycaster_for(bench, np.eye(4))
        for i, pose in enumerate(poses):
            rec = capture_frame(bench, pose["T_world_cam"], np.eye(4), timestamp_s=pose["timestamp_s"], raycaster=rc,
                                rng=np.random.default_rng([int(cfg.seed), session, i, 3]), shade_seed=session * 1000 + i)
            frames.append(frame_stats(rec, int(cfg.crop_px)))
    return summarise(frames, sessions, time.perf_counter() - t0)


def frame_stats(rec, crop_px):
    label, valid = rec["label"], rec["valid"]
    femur = label == FEMUR
    centre = femur_centre_px(label)
    h, w = label.shape
    if centre is None:
        return {"femur_px": 0}
    return {
        "femur_px": int(femur.sum()),
        "colour_edge_ratio": colour_edge_ratio(rec["rgb"], label),
        "crop_share": femur_crop_share(label, centre, crop_px),
        "centre_offset_px": [float(centre[0] - (h - 1) / 2), float(centre[1] - (w - 1) / 2)],
        "centre_offset_frac": [float(abs(centre[0] - (h - 1) / 2) / h), float(abs(centre[1] - (w - 1) / 2) / w)],
        "valid_fraction": float((femur & valid).sum() / femur.sum()),
    }


def summarise(frames, sessions, seconds):
    seen = [f for f in frames if f["femur_px"] > 0]
    ratio = np.array([f["colour_edge_ratio"] for f in seen])
    share = np.array([f["crop_share"] for f in seen])
    offset = np.array([f["centre_offset_px"] for f in seen])
    offset_frac = np.array([f["centre_offset_frac"] for f in seen])
    valid = np.array([f["valid_fraction"] for f in seen])
    bias = np.array([s["bias_rms_mm"] for s in sessions])
    res = {
        "n_sessions": len(sessions),
        "n_frames": len(frames),
        "n_frames_without_femur": len(frames) - len(seen),
        "n_femurs": len({s["femur"] for s in sessions}),
        "n_devices": len({s["device"] for s in sessions}),
        "colour_edge_ratio": float(np.nanmedian(ratio)),
        "colour_edge_ratio_p90": float(np.nanpercentile(ratio, 90)),
        "femur_crop_share_mean": float(share.mean()),
        "femur_crop_share_p10": float(np.percentile(share, 10)),
        "femur_crop_share_p90": float(np.percentile(share, 90)),
        "femur_centre_spread_px": float(np.sqrt(offset.var(axis=0).sum())),
        "femur_centre_offset_max_frac": [float(v) for v in offset_frac.max(axis=0)],
        "femur_valid_fraction_p10": float(np.percentile(valid, 10)),
        "femur_valid_fraction_p90": float(np.percentile(valid, 90)),
        "bias_rms_mm_p10": float(np.percentile(bias, 10)),
        "bias_rms_mm_p90": float(np.percentile(bias, 90)),
        "sessions": sessions,
        "seconds": seconds,
    }
    res["targets"] = {k: {"low": lo, "high": hi, "met": _met(res[k], lo, hi)} for k, (lo, hi) in TARGETS.items()}
    res["per_frame"] = {"colour_edge_ratio": ratio.tolist(), "crop_share": share.tolist(),
                        "centre_offset_px": offset.tolist(), "valid_fraction": valid.tolist()}
    return res


def _met(value, lo, hi):
    return bool((lo is None or value >= lo) and (hi is None or value <= hi))


def markdown(res):
    lines = ["# The digital twin's statistics", "",
             f"Written by `python experiments/twin_stats.py`: {res['n_sessions']} fresh dataset sessions, "
             f"{res['n_frames']} frames ({res['n_frames_without_femur']} without femur pixels), {res['seconds']:.0f} s. "
             "Definitions and targets: data_specs/twin.md.", "",
             "| statistic | twin | target | met |", "|---|---|---|---|"]
    for k, t in res["targets"].items():
        lo, hi = t["low"], t["high"]
        target = f"≥ {lo}" if hi is None else f"≤ {hi}" if lo is None else f"{lo}–{hi}"
        v = res[k]
        lines.append(f"| `{k}` | {v:.3g} | {target} | {'yes' if t['met'] else '**no**'} |")
    return "\n".join(lines) + "\n"


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = res["per_frame"]
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    panels = [("colour_edge_ratio", "colour edge ratio", per["colour_edge_ratio"]),
              ("crop_share", "femur share of the crop", per["crop_share"]),
              ("valid_fraction", "femur valid-depth fraction", per["valid_fraction"]),
              ("bias", "device bias RMS at 500 mm (mm)", [s["bias_rms_mm"] for s in res["sessions"]])]
    for ax, (_, title, values) in zip(axes, panels):
        ax.hist(np.asarray(values, float)[np.isfinite(values)], bins=20, color="#3b7dd8")
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(cfg, out_dir):
    res = measure(cfg, out_dir)
    plot(res, Path(out_dir) / "twin_stats.png")
    text = markdown(res)
    (Path(out_dir) / "twin_stats.md").write_text(text)
    if cfg.docs_path:
        Path(cfg.docs_path).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.docs_path).write_text(text)
    print(text)
    return res


if __name__ == "__main__":
    raise SystemExit(script_main(main, Path(__file__).parent / "configs" / "twin_stats.py", description=__doc__))
