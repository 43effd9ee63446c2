"""Calibration of the accept/reject decision on simulated good and bad registrations.

    python experiments/decision_calibration.py --out DIR [--config.KEY=VALUE ...] [--config.rows_path=DIR0/rows.json]

Registrations (``experiments/configs/decision_calibration.py``):

- ``global``: twin frames (femur pixels ``label == 1 & valid``, ground truth ``T_cam_femur``)
  registered from scratch by ``global_init.global_register``, and the same for synthetic
  ray-cast views of each model in random file frames (``synthetic``);
- ``local_minimum``: every other distinct hypothesis of the global search's second stage,
  refined by the final ICP as if it had been chosen;
- ``perturbed``: the true pose turned by 6-20 deg about a random axis through the distal
  centre and moved 0-10 mm, judged as it is (ICP with no iterations);
- ``ground_truth``: the true pose, judged as it is;
- ``wrong_bone``: twin frames registered from scratch to another person's femur (all wrong);
- ``blob``: compact, flat and spherical point sets (``blobs``) registered from scratch (all wrong).

A registration is good when the pose is within success_mm (at the distal centre) and
success_deg of the truth. Each is judged by ``decision.decide`` with the config's thresholds;
the curves sweep one threshold with the others fixed. Writes DIR/results.json (counts per
kind, false accepts, good-accept rate, the sweeps, times), DIR/config.json, DIR/rows.json (every
registration's figures; ``rows_path`` judges such a file again) and DIR/decision_calibration.png.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.configs import CONFIGS_DIR

CONFIG = Path(__file__).parent / "configs" / "decision_calibration.py"
RMS_RATIOS = np.round(np.arange(1.0, 4.01, 0.05), 3)
FITNESSES = np.round(np.arange(0.5, 1.001, 0.01), 3)


def twin_frames(cfg):
    """Frame dicts (points (N, 3) float32, T_model_points (4, 4), protocol, flexion, knee) of the twin.

    The twin as ``mreg simulate`` configures it (mreg/configs/simulate.py), with this
    config's protocol sizes, anatomy folder and ``model`` as its only population femur (deformed per
    session); ``knee`` is the session's knee (its femur mesh is the frames' true model).
    """
    from mreg.config import load_config
    from mreg.sim import run
    from mreg.sim.capture import capture_frame, make_bench, raycaster_for

    sim = load_config(CONFIGS_DIR / "simulate.py")
    sim.seed = int(cfg.seed)
    sim.anatomy.dir, sim.anatomy.population = str(cfg.anatomy.dir), (str(cfg.model),)
    sim.static.n_poses, sim.static.frames_per_pose = int(cfg.static_poses), 1
    sim.static.distance_mm, sim.static.cone_deg = tuple(cfg.static_distance_mm), float(cfg.static_cone_deg)
    sim.hand_held.duration_s = float(cfg.hand_held_s)
    for session in range(int(cfg.sessions)):
        flex = float(cfg.flexions_deg[session % len(cfg.flexions_deg)])
        bench = make_bench(sim, session=session, flexion_deg=flex, exposure=float(cfg.exposures[session % len(cfg.exposures)]))
        specs = []
        for protocol, stride in (("static", 1), ("hand_held", int(cfg.hand_held_stride))):
            sim.protocol = protocol
            specs += [(protocol, s) for s in run.protocol_frames(bench, sim)[::stride]]
        for i, (protocol, spec) in enumerate(specs):
            T_wf = np.asarray(spec["T_world_femur"])
            rng = np.random.default_rng([int(cfg.seed), session, i])
            fr = capture_frame(bench, spec["T_world_cam"], T_wf, timestamp_s=spec["timestamp_s"], rng=rng,
                               raycaster=raycaster_for(bench, T_wf), T_world_femur_tracker=spec["T_world_femur_tracker"],
                               shade_seed=i)
            mask = (fr["label"] == 1) & fr["valid"]
            yield dict(points=fr["xyz"][mask].astype(np.float32), T_model_points=np.linalg.inv(fr["T_cam_femur"]),
                       protocol=protocol, flexion=flex, knee=bench.knee)


def synthetic_frames(cfg, model, rng, n):
    """n ray-cast views of the model placed as in the twin's set-up, with the D415's depth noise."""
    from mreg.registration import synthetic
    from mreg.sim.d415 import expected_depth_noise_mm

    for k in range(n):
        T_fc = synthetic.setup_camera(model.frame, rng)
        pts, _ = synthetic.partial_view(model.mesh, T_fc, n_points=4000, noise_mm=expected_depth_noise_mm, seed=int(rng.integers(1 << 30)),
                                axis=model.frame.mechanical_axis)
        yield dict(points=pts.astype(np.float32), T_model_points=T_fc, protocol="synthetic", flexion=float("nan"))


def blobs(rng, n):
    """Point sets that are no femur view (camera frame, ~500 mm away): 40 points 2 mm across, 300 points
    10 mm across, plane patches 30 and 60 mm across (0.3 mm noise), a spherical cap 60 mm across."""
    for k in range(n):
        c = np.array([0.0, 0.0, 500.0]) + rng.uniform(-50, 50, 3)
        kind = k % 5
        if kind == 0:
            p = c + rng.uniform(-1.0, 1.0, (40, 3))
        elif kind == 1:
            p = c + rng.uniform(-5.0, 5.0, (300, 3))
        elif kind in (2, 3):
            uv = rng.uniform(-15.0, 15.0, (800, 2)) * (1 if kind == 2 else 2)
            p = c + np.stack([uv[:, 0], uv[:, 1], 0.3 * rng.standard_normal(800)], 1)
        else:
            uv = rng.uniform(-30.0, 30.0, (1500, 2))
            p = c + np.stack([uv[:, 0], uv[:, 1], -np.sqrt(50.0 ** 2 - np.sum(uv ** 2, 1))], 1)
        yield p.astype(np.float32)


def judge(model, points, T, icp_cfg, iterations=None):
    """ICPResult (NumPy) of the padded points from pose T: refined by icp_cfg, or with iterations=0 judged as is."""
    import jax.numpy as jnp

    from mreg.registration import icp

    cfg = icp_cfg if iterations is None else icp_cfg._replace(max_iterations=int(iterations))
    pp, wp = icp.pad_points(points)
    return icp.to_numpy(icp.icp(model.field, jnp.asarray(pp), jnp.asarray(wp), jnp.asarray(T, jnp.float32), cfg=cfg))


def simulate(cfg, gcfg):
    """Rows (dicts of a registration's kind, truth and figures) of every registration the config asks for."""
    from mreg.registration import bone_model
    from mreg.registration import decision
    from mreg.registration import global_init
    from mreg.registration import icp
    from mreg.registration import synthetic
    from mreg.sim.anatomy import anatomy_dir
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(int(cfg.seed))
    adir = anatomy_dir(cfg.anatomy.dir or None)
    cache = cfg.field_cache_dir or None
    model = bone_model.load_bone_model(adir / cfg.model, cache_dir=cache)
    wrong = bone_model.load_bone_model(adir / cfg.wrong_model, cache_dir=cache)
    ok_pose = lambda T, T_true, m: (lambda e: (e[0] <= cfg.success_mm and e[1] <= cfg.success_deg, e))(  # noqa: E731
        synthetic.pose_error(T, T_true, m.distal_centre))
    rows = []

    def add(kind, res, noise, good, err, protocol, runner_up=None, cost=None, **extra):
        rows.append(dict(kind=kind, protocol=protocol, good=bool(good), err_mm=float(err[0]), err_deg=float(err[1]),
                         **{k: float(getattr(res, k)) for k in FIGURES}, status=int(res.status),
                         covariance=np.asarray(res.covariance, np.float64).tolist(),
                         noise_mm=float(np.sqrt(np.mean(np.square(noise)))), runner_up=runner_up, cost=cost, **extra))

    def from_scratch(kind, m, fr, truth=True):
        g = global_init.global_register(m, fr["points"], None, gcfg)
        noise = decision.expected_residual_mm(m.field, fr["points"], g.T_femur_cam)
        good, err = ok_pose(g.T_femur_cam, fr["T_model_points"], m) if truth else (False, (np.inf, np.inf))
        extra = {}
        if kind == "wrong_bone":  # where the registration to another bone puts the anatomy against the true one
            extra = dict(zip(("anat_err_mm", "anat_err_deg"), anatomical_error(g.T_femur_cam, m, fr["T_model_points"], model)))
        add(kind, icp.to_numpy(g.icp), noise, good, err, fr["protocol"], g.runner_up_cost_mm, float(g.candidate_costs[0]),
            seconds=g.seconds, **extra)
        return g

    session_models = {}
    for k, fr in enumerate(twin_frames(cfg)):
        # the twin's frames registered to the session's own (deformed) femur
        key = fr["knee"].femur_source.instance
        if key not in session_models:
            session_models = {key: bone_model.load_bone_model(fr["knee"].meshes["femur"], side=fr["knee"].side, cache_dir=cache)}
        model = session_models[key]
        g = from_scratch("global", model, fr)
        T_p = synthetic.perturb(fr["T_model_points"], np.radians(rng.uniform(*cfg.perturb_deg)), rng.uniform(*cfg.perturb_mm),
                        model.distal_centre, rng)
        for kind, T, iterations in ([("local_minimum", T, None) for T in g.candidates[1:]]
                                    + [("perturbed", T_p, 0), ("ground_truth", fr["T_model_points"], 0)]):
            res = judge(model, fr["points"], T, gcfg.icp, iterations)
            noise = decision.expected_residual_mm(model.field, fr["points"], res.pose)
            add(kind, res, noise, *ok_pose(res.pose, fr["T_model_points"], model), fr["protocol"])
        if k % int(cfg.wrong_model_every) == 0:
            from_scratch("wrong_bone", wrong, fr, truth=False)
    for name in cfg.synthetic_models:
        base = bone_model.load_bone_model(adir / name, cache_dir=cache)
        for f in range(int(cfg.file_frames)):
            m = base
            if f:
                T_file = np.eye(4)
                T_file[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
                T_file[:3, 3] = rng.uniform(-300, 300, 3)
                m = bone_model.load_bone_model(base.mesh.transformed(T_file), cache_dir=cache)
            for fr in synthetic_frames(cfg, m, rng, int(cfg.synthetic_views)):
                from_scratch("global", m, fr)
    for p in blobs(rng, int(cfg.blobs)):
        try:
            from_scratch("blob", model, dict(points=p, T_model_points=np.eye(4), protocol="blob"), truth=False)
        except icp.RegistrationError as e:
            rows.append(dict(kind="blob", protocol="blob", good=False, err_mm=np.inf, err_deg=np.inf, refused_before=str(e)))

    return rows


def analyse(rows, dcfg):
    """The results dict: confusion overall and per kind, sweeps, the figures' distributions, times."""
    g = [r for r in rows if r["kind"] == "global"]
    results = dict(decision=dict(dcfg._asdict()), by_kind=by_kind(rows, dcfg), overall=confusion(rows, dcfg),
                   global_seconds=summary([r["seconds"] for r in g[1:]]))
    for name, pick in (("twin", lambda r: r["protocol"] in ("static", "hand_held")),
                       ("synthetic", lambda r: r["protocol"] == "synthetic")):
        sel = [r for r in g if pick(r)]
        results[f"init_success_{name}"] = dict(n=len(sel), success=float(np.mean([r["good"] for r in sel])) if sel else None)
    wb = [r for r in rows if r["kind"] == "wrong_bone"]
    results["wrong_bone_anatomical_error"] = dict(mm=summary([r["anat_err_mm"] for r in wb]),
                                                  deg=summary([r["anat_err_deg"] for r in wb]))
    results["sweeps"] = dict(
        max_rms_ratio=sweep(rows, dcfg, "max_rms_ratio", RMS_RATIOS),
        min_fitness=sweep(rows, dcfg, "min_fitness", FITNESSES))
    results["good_figures"] = figures(rows, lambda r: r["good"])
    results["bad_figures"] = figures(rows, lambda r: not r["good"])
    results["bad_figures_not_wrong_bone"] = figures(rows, lambda r: not r["good"] and r["kind"] != "wrong_bone")
    return results


def main(cfg, out_dir):
    from mreg.registration import decision
    from mreg.registration import global_init

    out = Path(out_dir)
    gcfg = global_init.GlobalConfig()._replace(**dict(cfg.global_init))
    gcfg = gcfg._replace(decision=decision.DecisionConfig()._replace(**dict(cfg.decision)))
    if cfg.rows_path:
        rows = json.loads(Path(cfg.rows_path).read_text())
    else:
        t0 = time.perf_counter()
        rows = simulate(cfg, gcfg)
        print(f"{len(rows)} registrations in {time.perf_counter() - t0:.0f} s")
        (out / "rows.json").write_text(json.dumps(rows))
    results = analyse(rows, gcfg.decision)
    plot(out / "decision_calibration.png", results, rows, gcfg.decision)
    o = results["overall"]
    print(f"init success twin {results['init_success_twin']}, synthetic {results['init_success_synthetic']}; "
          f"good accepted {o['good_accepted']}/{o['good']} ({o['good_accept_rate']:.4f}), bad accepted {o['bad_accepted']}/{o['bad']}; "
          f"global registration {results['global_seconds']}")
    return results


FIGURES = ("n_valid", "n_inliers", "fitness", "rmse_mm", "condition", "radius_mm", "thickness_mm")


def anatomical_error(T_model_cam, model, T_true_model_cam, true_model):
    """(mm, deg) between the anatomical frame where a registration to ``model`` puts it and where it truly is
    (``true_model`` at its true pose): the origins' distance (distal centres) and the relative rotation."""
    from mreg.geometry import se3_np

    A_est = se3_np.inverse(T_model_cam) @ model.frame.T_femur_anat  # T_cam_anat
    A_true = se3_np.inverse(T_true_model_cam) @ true_model.frame.T_femur_anat
    return (float(np.linalg.norm(A_est[:3, 3] - A_true[:3, 3])),
            float(se3_np.rotation_angle_deg(A_est[:3, :3].T @ A_true[:3, :3])))


def as_result(row):
    """An ICPResult (NumPy) carrying a row's figures, for decide()."""
    from mreg.registration import icp

    return icp.ICPResult(pose=np.eye(4), n_outside=0, hessian=np.zeros((6, 6)), covariance=np.asarray(row["covariance"]),
                       iterations=0, converged=True,
                       status=row["status"], **{k: row[k] for k in FIGURES})


def summary(x):
    x = np.asarray(x, np.float64)
    return dict(n=int(len(x)), median=float(np.median(x)), p90=float(np.percentile(x, 90)), max=float(x.max())) if len(x) else {}


def _accepts(rows, dcfg):
    from mreg.registration import decision

    out = []
    for r in rows:
        if "refused_before" in r:  # refused before any registration (too few points)
            out.append(False)
            continue
        out.append(decision.decide(as_result(r), r["noise_mm"], dcfg, runner_up_cost_mm=r["runner_up"], cost_mm=r["cost"]).accept)
    return np.array(out, bool)


def confusion(rows, dcfg):
    acc = _accepts(rows, dcfg)
    good = np.array([r["good"] for r in rows], bool)
    return dict(good=int(good.sum()), bad=int((~good).sum()), good_accepted=int((acc & good).sum()),
                bad_accepted=int((acc & ~good).sum()), good_accept_rate=float(acc[good].mean()) if good.any() else float("nan"),
                false_accepts=[dict(kind=r["kind"], protocol=r["protocol"], err_mm=r["err_mm"], err_deg=r["err_deg"])
                               for r, a in zip(rows, acc) if a and not r["good"]])


def by_kind(rows, dcfg):
    kinds = sorted({r["kind"] for r in rows})
    return {k: {key: v for key, v in confusion([r for r in rows if r["kind"] == k], dcfg).items() if key != "false_accepts"}
            for k in kinds}


def sweep(rows, dcfg, name, values):
    """Accept rates of good poses, of wrong poses (other than wrong_bone) and of wrong_bone registrations
    as one threshold runs through values, the others as configured."""
    good = np.array([r["good"] for r in rows], bool)
    wb = np.array([r["kind"] == "wrong_bone" for r in rows], bool)
    out = []
    for v in values:
        acc = _accepts(rows, dcfg._replace(**{name: float(v)}))
        out.append(dict(value=float(v), good_accept_rate=float(acc[good].mean()),
                        bad_accept_rate=float(acc[~good & ~wb].mean()), bad_accepted=int((acc & ~good & ~wb).sum()),
                        wrong_bone_accept_rate=float(acc[wb].mean()) if wb.any() else float("nan")))
    return out


def figures(rows, pick):
    """Distributions of the tested figures over the picked rows."""
    from mreg.registration import decision

    sel = [r for r in rows if pick(r) and "refused_before" not in r]
    ratio = [r["rmse_mm"] / r["noise_mm"] for r in sel]
    fit = [r["fitness"] for r in sel]
    cond = [r["condition"] for r in sel]
    rot = [decision.rotation_std_deg(r["covariance"]) for r in sel]
    margin = [r["runner_up"] / r["cost"] for r in sel if r.get("cost") is not None and np.isfinite(r["runner_up"])]
    pct = lambda x: dict(zip(("p0", "p1", "p5", "p50", "p95", "p99", "p100"), np.percentile(x, [0, 1, 5, 50, 95, 99, 100]).tolist())) if x else {}  # noqa: E731
    return dict(n=len(sel), rms_over_noise=pct(ratio), fitness=pct(fit), condition=pct(cond), rot_std_deg=pct(rot),
                cost_margin=pct(margin))


def plot(path, results, rows, dcfg):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    for name, style in (("max_rms_ratio", "o-"), ("min_fitness", "s-")):
        sw = results["sweeps"][name]
        good = [s["good_accept_rate"] for s in sw]
        line, = ax[0].plot([s["bad_accept_rate"] for s in sw], good, style, ms=3, label=f"{name}: wrong poses")
        ax[0].plot([s["wrong_bone_accept_rate"] for s in sw], good, style, ms=2, mfc="none", alpha=0.5,
                   color=line.get_color(), label=f"{name}: wrong bone")
        cur = min(sw, key=lambda s: abs(s["value"] - getattr(dcfg, name)))
        ax[0].plot(cur["bad_accept_rate"], cur["good_accept_rate"], "k*", ms=12)
    ax[0].set_xlabel("accepted (fraction of the wrong poses / of the wrong-bone registrations)")
    ax[0].set_ylabel("good poses accepted (fraction)")
    ax[0].set_xscale("symlog", linthresh=1e-3)
    ax[0].set_title("one threshold swept, the others fixed (star: configured)")
    ax[0].legend(fontsize=8)
    ax[0].grid(alpha=0.3)
    classes = (("good", "tab:green", lambda r: r["good"]),
               ("wrong pose", "tab:red", lambda r: not r["good"] and r["kind"] != "wrong_bone"),
               ("wrong bone", "tab:orange", lambda r: r["kind"] == "wrong_bone"))
    for label, colour, pick in classes:
        sel = [r for r in rows if pick(r) and "refused_before" not in r]
        ax[1].scatter([r["noise_mm"] for r in sel], [min(r["rmse_mm"], 10.0) for r in sel], s=6, c=colour, alpha=0.5,
                      label=f"{label} ({len(sel)})")
    xs = np.linspace(0.0, 2.0, 50)
    ax[1].plot(xs, dcfg.max_rms_ratio * np.hypot(xs, dcfg.model_error_mm), "k-", label="residual limit")
    ax[1].set_xlabel("expected residual noise at the points (RMS, mm)")
    ax[1].set_ylabel("ICP residual RMS (mm, capped at 10)")
    ax[1].set_yscale("log")
    ax[1].legend()
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
