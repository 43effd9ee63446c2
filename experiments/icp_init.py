"""Automatic initialisation: success rate of multi-start ICP vs a single ICP run (and FPFH + RANSAC).

Random initial poses (rotation angle uniform in [0, max_deg] deg about a random axis through the
distal centre, translation uniform in [0, max_mm] mm in a random direction) for a noisy ray-cast
view of the distal femur. Success: final error below 2 mm (at the distal centre) and 2 deg.
Writes DIR/results.json, DIR/config.json and DIR/icp_init.png.

    python experiments/icp_init.py --out runs/icp_init [--config.trials=30 ...]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mreg.cli import script_main

CONFIG = Path(__file__).parent / "configs" / "icp_init.py"
SUCCESS_MM, SUCCESS_DEG = 2.0, 2.0


def _success(mm, deg):
    return (mm < SUCCESS_MM) & (deg < SUCCESS_DEG)


def _view(cfg, mesh, k):
    """(points, T_model_points) of trial k's noisy view."""
    from mreg.registration import synthetic

    pts, T_cf = synthetic.partial_view(mesh, n_points=int(cfg.points), noise_mm=float(cfg.noise_mm), seed=int(cfg.seed) + k)
    return pts, np.linalg.inv(T_cf)


def single_and_multi_start(cfg, mesh, field, icp_cfg, rots):
    """Rows (initial offset, both methods' errors and seconds) of single ICP and multi-start ICP from random poses."""
    from mreg.registration import icp
    from mreg.registration import init
    from mreg.registration import synthetic

    c = synthetic.distal_centre(mesh.vertices)
    rng = np.random.default_rng(int(cfg.seed))
    rows = []
    ms_fn = jax.jit(lambda P, T0: icp.icp_batch(field, P, None, T0, cfg=icp_cfg))
    for k in range(int(cfg.trials)):
        pts, T_true = _view(cfg, mesh, k)
        ang, tr = rng.uniform(0, float(cfg.max_deg)), rng.uniform(0, float(cfg.max_mm))
        T0 = synthetic.perturb(T_true, np.radians(ang), tr, c, rng)
        P = jnp.asarray(pts, jnp.float32)
        t = time.perf_counter()
        single = jax.block_until_ready(icp.icp(field, P, None, jnp.asarray(T0, jnp.float32), cfg=icp_cfg))
        t_single = time.perf_counter() - t
        starts = jnp.asarray(init.initial_poses(pts, None, rots, T_guess=T0), jnp.float32)
        t = time.perf_counter()
        allr = jax.block_until_ready(ms_fn(P, starts))
        t_multi = time.perf_counter() - t
        best = int(jnp.argmin(init.selection_cost(allr, icp_cfg)))
        e_s = synthetic.pose_error(np.asarray(single.pose), T_true, c)
        e_m = synthetic.pose_error(np.asarray(allr.pose[best]), T_true, c)
        rows.append(dict(init_deg=ang, init_mm=tr, single_mm=e_s[0], single_deg=e_s[1], multi_mm=e_m[0],
                         multi_deg=e_m[1], single_s=t_single, multi_s=t_multi))
    return rows


def fpfh_ransac_trials(cfg, mesh, field, icp_cfg):
    """FPFH + RANSAC then ICP (independent of the initial pose): error (mm, deg) and seconds per trial."""
    from mreg.registration import icp
    from mreg.registration import init
    from mreg.registration import synthetic

    c = synthetic.distal_centre(mesh.vertices)
    fp = []
    for k in range(int(cfg.fpfh_trials)):
        pts, T_true = _view(cfg, mesh, k)
        t = time.perf_counter()
        T_g, _ = init.fpfh_ransac(pts, mesh.vertices[mesh.vertices[:, 2] < mesh.vertices[:, 2].min() + 120], seed=k)
        r = icp.icp(field, jnp.asarray(pts, jnp.float32), None, jnp.asarray(T_g, jnp.float32), cfg=icp_cfg)
        e = synthetic.pose_error(np.asarray(r.pose), T_true, c)
        fp.append(dict(mm=e[0], deg=e[1], s=time.perf_counter() - t))
    return fp


def summarise(cfg, rows, fp, n_starts):
    arr = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    s_single = _success(arr["single_mm"], arr["single_deg"])
    s_multi = _success(arr["multi_mm"], arr["multi_deg"])
    fp_ok = [_success(f["mm"], f["deg"]) for f in fp]
    return {
        "trials": int(cfg.trials), "init_range_deg_mm": [float(cfg.max_deg), float(cfg.max_mm)], "n_starts": n_starts,
        "success_threshold_mm_deg": [SUCCESS_MM, SUCCESS_DEG],
        "single_success_rate": float(s_single.mean()), "multi_start_success_rate": float(s_multi.mean()),
        "single_median_error_mm_deg": [float(np.median(arr["single_mm"])), float(np.median(arr["single_deg"]))],
        "multi_start_median_error_mm_deg": [float(np.median(arr["multi_mm"])), float(np.median(arr["multi_deg"]))],
        "single_ms_median": 1e3 * float(np.median(arr["single_s"][1:])),
        "multi_start_ms_median": 1e3 * float(np.median(arr["multi_s"][1:])),
        "fpfh_ransac_icp_success_rate": float(np.mean(fp_ok)) if fp else None,
        "fpfh_ransac_icp_ms_median": 1e3 * float(np.median([f["s"] for f in fp])) if fp else None,
        "fpfh_trials": len(fp),
        "rows": rows,
    }


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arr = {k: np.array([r[k] for r in results["rows"]]) for k in results["rows"][0]}
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for a, key in zip(ax, ["deg", "mm"]):
        a.scatter(arr["init_deg"], arr[f"single_{key}"], label="single ICP", marker="x")
        a.scatter(arr["init_deg"], arr[f"multi_{key}"], label=f"multi-start ({results['n_starts']})", marker="o",
                  facecolors="none", edgecolors="C1")
        a.axhline(SUCCESS_MM, color="k", lw=0.5)
        a.set_yscale("log")
        a.set_xlabel("initial rotation offset (deg)")
        a.set_ylabel(f"final error ({key})")
        a.legend()
    fig.suptitle(f"success: single {results['single_success_rate']:.0%}, multi-start {results['multi_start_success_rate']:.0%}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(cfg, out_dir):
    from mreg.registration.field import cached_field
    from mreg.registration import icp
    from mreg.registration import init
    from mreg.sim.anatomy import load_bone

    mesh = load_bone("femur")
    field, _ = cached_field(mesh, cache_dir=cfg.cache_dir or None)
    icp_cfg = icp.ICPConfig(max_iterations=30)
    rots = init.rotation_set()
    rows = single_and_multi_start(cfg, mesh, field, icp_cfg, rots)
    fp = fpfh_ransac_trials(cfg, mesh, field, icp_cfg)
    results = summarise(cfg, rows, fp, int(len(rots)))
    plot(results, Path(out_dir) / "icp_init.png")
    print(json.dumps({k: v for k, v in results.items() if k != "rows"}, indent=2, default=float))
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
