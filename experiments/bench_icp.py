"""Benchmark: jitted JAX point-to-plane ICP (closest-point field) vs Open3D legacy point-to-plane ICP.

Identical inputs: a noisy ray-cast view of the distal femur (default 3,000 points) from an
anterior-inferior camera, the same initial poses (tracking-like offsets), the same maximum
iteration count (30) and correspondence gate. Writes DIR/results.json with jax_ms, open3d_ms,
speedup (= open3d_ms / jax_ms), pose_diff_mm / pose_diff_deg (between the two results, at the
distal centre), batch_registrations_per_s (64 initial poses vmapped) and more.

Each CPU placement is measured in a fresh child process (XLA sizes its CPU thread pool from the
process's CPU affinity at start-up, see mreg/cpu.py): pinned to one core and free on all cores.
The headline figures take each library at its own best placement (JAX: one core, XLA's
cross-core hand-offs cost more than they gain at this size; Open3D: all cores, its OpenMP
correspondence search gains from them); ``by_cpus`` holds every measurement.

    python experiments/bench_icp.py --out runs/bench_icp [--config.points=3000 --config.cpus="(1,'all')" ...]
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main

CONFIG = Path(__file__).parent / "configs" / "bench_icp.py"


def median_ms(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def jax_timings(cfg, field, P, W, inits):
    """JAX ICP from each initial pose: (results, median ms, median ms with all iterations forced)."""
    import jax
    import jax.numpy as jnp

    from mreg.registration import icp

    icp_cfg = icp.ICPConfig(max_iterations=cfg.iterations, max_distance_mm=cfg.gate_mm)
    cfg_fixed = icp_cfg._replace(step_tol_mm=0.0, step_tol_rad=0.0)
    T0s = [jnp.asarray(T, jnp.float32) for T in inits]
    run = lambda T0, cf=icp_cfg: jax.block_until_ready(icp.icp(field, P, W, T0, cfg=cf))  # noqa: E731
    jres = [run(T0) for T0 in T0s]  # warm-up + results
    run(T0s[0], cfg_fixed)
    jax_ms = float(np.median([median_ms(lambda: run(T0), cfg.repeats) for T0 in T0s]))
    jax_fixed_ms = float(np.median([median_ms(lambda: run(T0, cfg_fixed), cfg.repeats) for T0 in T0s[:3]]))
    return jres, jax_ms, jax_fixed_ms


def open3d_setup(mesh, pts):
    """(source cloud, target cloud of the model's vertices with vertex normals, the legacy mesh) for Open3D's ICP."""
    import open3d as o3d

    from mreg.io.mesh import to_open3d

    om = to_open3d(mesh)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices))
    tgt.normals = om.vertex_normals
    return src, tgt, om


def open3d_timings(cfg, src, tgt, inits):
    """Open3D legacy point-to-plane ICP from each initial pose (same gate and maximum iterations):
    (results, median ms, median ms with all iterations forced)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=cfg.iterations)  # default relative 1e-6 criteria
    est = reg.TransformationEstimationPointToPlane()
    o3d_run = lambda T0: reg.registration_icp(src, tgt, cfg.gate_mm, T0, est, crit)  # noqa: E731
    ores = [o3d_run(T0) for T0 in inits]
    open3d_ms = float(np.median([median_ms(lambda: o3d_run(T0), cfg.repeats) for T0 in inits]))
    crit_all = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=cfg.iterations)
    open3d_fixed_ms = float(np.median([median_ms(lambda: reg.registration_icp(src, tgt, cfg.gate_mm, T0, est, crit_all),
                                                 cfg.repeats) for T0 in inits[:3]]))
    return ores, open3d_ms, open3d_fixed_ms


def exact_nn_mode_diffs(cfg, mesh, om, src, tgt, P, W, inits, c):
    """(mm, deg) between JAX and Open3D in the oracle mode (exact NN to the same vertices, no damping, all
    iterations on both sides), from the first two initial poses."""
    import jax.numpy as jnp
    import open3d as o3d

    from mreg.registration import correspondences
    from mreg.registration import icp
    from mreg.registration import synthetic

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPlane()
    crit_all = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=cfg.iterations)
    vm = correspondences.VertexModel(jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(np.asarray(om.vertex_normals), jnp.float32))
    cfg_nn = icp.ICPConfig(correspondence="vertex_nn", max_iterations=cfg.iterations, step_tol_mm=0.0, step_tol_rad=0.0,
                         damping=0.0, max_distance_mm=cfg.gate_mm)
    nn_diffs = []
    for T0 in inits[:2]:
        o = reg.registration_icp(src, tgt, cfg.gate_mm, T0, est, crit_all)
        j = icp.icp(vm, P, W, jnp.asarray(T0, jnp.float32), cfg=cfg_nn)
        nn_diffs.append(synthetic.pose_error(np.asarray(j.pose), o.transformation, c))
    return np.array(nn_diffs)


def batch_timing(cfg, field, P, W, Tb):
    """(median ms of one vmapped ICP over the initial poses Tb, its results)."""
    import jax

    from mreg.registration import icp

    icp_cfg = icp.ICPConfig(max_iterations=cfg.iterations, max_distance_mm=cfg.gate_mm)
    batch = jax.jit(lambda T: icp.icp_batch(field, P, W, T, cfg=icp_cfg))
    jax.block_until_ready(batch(Tb))
    batch_ms = median_ms(lambda: jax.block_until_ready(batch(Tb)), 3)
    return batch_ms, batch(Tb)


def measure(cfg, n_cpus):
    """All timings and results with this process pinned to ``n_cpus`` CPUs (run in a fresh child)."""
    from mreg.cpu import pin_to_cpus

    cpus = pin_to_cpus(n_cpus)
    import jax
    import jax.numpy as jnp
    import open3d as o3d

    from mreg.registration.field import cached_field
    from mreg.registration import synthetic
    from mreg.sim.anatomy import load_bone

    mesh = load_bone("femur")
    t = time.perf_counter()
    field, fpath = cached_field(mesh, voxel_mm=cfg.voxel_mm, cache_dir=cfg.cache_dir or None)
    field_s = time.perf_counter() - t
    pts, T_cam_femur = synthetic.partial_view(mesh, n_points=cfg.points, noise_mm=cfg.noise_mm, seed=0)
    T_true = np.linalg.inv(T_cam_femur)
    c = synthetic.distal_centre(mesh.vertices)
    rng = np.random.default_rng(0)
    inits = [synthetic.perturb(T_true, np.radians(cfg.offset_deg), cfg.offset_mm, c, rng) for _ in range(cfg.starts)]
    P = jnp.asarray(pts, jnp.float32)
    W = jnp.ones(len(pts), jnp.float32)

    jres, jax_ms, jax_fixed_ms = jax_timings(cfg, field, P, W, inits)
    src, tgt, om = open3d_setup(mesh, pts)
    ores, open3d_ms, open3d_fixed_ms = open3d_timings(cfg, src, tgt, inits)
    diffs = np.array([synthetic.pose_error(np.asarray(j.pose), o.transformation, c) for j, o in zip(jres, ores)])
    err_jax = np.array([synthetic.pose_error(np.asarray(j.pose), T_true, c) for j in jres])
    err_o3d = np.array([synthetic.pose_error(o.transformation, T_true, c) for o in ores])
    nn_diffs = exact_nn_mode_diffs(cfg, mesh, om, src, tgt, P, W, inits, c)
    Tb = jnp.asarray(np.stack([synthetic.perturb(T_true, np.radians(15), 15, c, rng) for _ in range(cfg.batch)]), jnp.float32)
    batch_ms, bres = batch_timing(cfg, field, P, W, Tb)

    return {
        "cpus": cpus,
        "jax_ms": jax_ms,
        "open3d_ms": open3d_ms,
        "jax_ms_fixed_iterations": jax_fixed_ms,  # all max_iterations, no early stop (both sides)
        "open3d_ms_fixed_iterations": open3d_fixed_ms,
        "batch_ms": batch_ms,
        "batch_registrations_per_s": cfg.batch / (batch_ms / 1e3),
        "batch_converged_fraction": float(np.mean(np.asarray(bres.converged))),
        "pose_diff_mm": float(np.median(diffs[:, 0])),
        "pose_diff_deg": float(np.median(diffs[:, 1])),
        "pose_diff_exact_nn_mode_mm": float(nn_diffs[:, 0].max()),
        "pose_diff_exact_nn_mode_deg": float(nn_diffs[:, 1].max()),
        "jax_iterations_median": float(np.median([int(j.iterations) for j in jres])),
        "jax_error_mm_median": float(np.median(err_jax[:, 0])),
        "jax_error_deg_median": float(np.median(err_jax[:, 1])),
        "open3d_error_mm_median": float(np.median(err_o3d[:, 0])),
        "open3d_error_deg_median": float(np.median(err_o3d[:, 1])),
        "n_points": int(len(pts)),
        "field_shape": [int(s) for s in np.asarray(field.shape)],
        "field_load_or_build_s": field_s,
        "field_path": str(fpath),
        "versions": {"jax": jax.__version__, "open3d": o3d.__version__},
    }


def _child(cfg, n_cpus, queue):
    queue.put(measure(cfg, n_cpus))


def measure_placements(cfg, n_all):
    """{str(n_cpus): measure(cfg, n_cpus)} for each placement in ``cfg.cpus``, each in a fresh child process."""
    placements = sorted({n_all if c == "all" else min(int(c), n_all) for c in cfg.cpus})
    ctx = mp.get_context("spawn")  # a fresh interpreter per placement: XLA's thread pool follows the affinity
    by_cpus = {}
    for n in placements:
        q = ctx.Queue()
        proc = ctx.Process(target=_child, args=(cfg, n, q))
        proc.start()
        by_cpus[str(n)] = q.get()
        proc.join()
        print(f"{n} CPU(s): JAX {by_cpus[str(n)]['jax_ms']:.3f} ms, Open3D {by_cpus[str(n)]['open3d_ms']:.3f} ms")
    return by_cpus


def main(cfg, out_dir):
    from mreg.cpu import allowed_cpus

    n_all = len(allowed_cpus())
    by_cpus = measure_placements(cfg, n_all)
    best_jax = min(by_cpus, key=lambda k: by_cpus[k]["jax_ms"])
    best_o3d = min(by_cpus, key=lambda k: by_cpus[k]["open3d_ms"])
    J, O = by_cpus[best_jax], by_cpus[best_o3d]
    results = {
        "jax_ms": J["jax_ms"],
        "open3d_ms": O["open3d_ms"],
        "speedup": O["open3d_ms"] / J["jax_ms"],
        "pose_diff_mm": J["pose_diff_mm"],
        "pose_diff_deg": J["pose_diff_deg"],
        "batch_registrations_per_s": max(r["batch_registrations_per_s"] for r in by_cpus.values()),
        "jax_cpus": int(best_jax),
        "open3d_cpus": int(best_o3d),
        "speedup_same_cpus": {k: r["open3d_ms"] / r["jax_ms"] for k, r in by_cpus.items()},
        "speedup_fixed_iterations": O["open3d_ms_fixed_iterations"] / J["jax_ms_fixed_iterations"],
        "pose_diff_exact_nn_mode_mm": J["pose_diff_exact_nn_mode_mm"],
        "pose_diff_exact_nn_mode_deg": J["pose_diff_exact_nn_mode_deg"],
        "jax_iterations_median": J["jax_iterations_median"],
        "jax_error_mm_median": J["jax_error_mm_median"],
        "jax_error_deg_median": J["jax_error_deg_median"],
        "open3d_error_mm_median": O["open3d_error_mm_median"],
        "open3d_error_deg_median": O["open3d_error_deg_median"],
        "batch_size": cfg.batch,
        "n_points": J["n_points"],
        "noise_mm": cfg.noise_mm,
        "max_iterations": cfg.iterations,
        "initial_offset_deg_mm": [cfg.offset_deg, cfg.offset_mm],
        "voxel_mm": cfg.voxel_mm,
        "field_shape": J["field_shape"],
        "field_path": J["field_path"],
        "by_cpus": by_cpus,
        "open3d_target": "femur mesh vertices with vertex normals (legacy KD-tree NN)",
        "note": "pose_diff_* compares the field-based JAX result (closest point on triangles) with Open3D's "
                "(nearest vertex of a ~5 mm mesh); pose_diff_exact_nn_mode_* runs JAX with the same exact-NN "
                "correspondences, no damping and all iterations on both sides. jax_ms / open3d_ms: each at its "
                "best CPU placement (jax_cpus / open3d_cpus); speedup_same_cpus compares at equal placement.",
        "jax_correspondences": "nearest-voxel closest-point field (closest point on triangles + triangle normal)",
        "machine": {"cpus": n_all, "platform": platform.platform(), **J["versions"],
                    "load_avg_1min_after": os.getloadavg()[0]},
    }
    print(json.dumps({k: results[k] for k in list(results)[:10]}, indent=2))
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
