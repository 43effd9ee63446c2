"""``mreg register --model MESH --points PLY|NPZ [--init T]``: register a point set to a femur mesh.

Model: a femur mesh in its own file frame (any orientation; m or mm), made into a
``bone_model.BoneModel`` (anatomical frame, closest-point field over the distal region along the
mechanical axis). Points: a PLY point cloud, or an NPZ with ``points`` (N, 3) mm and optionally
``weights`` (N,). Init: a 4x4 T_model_points as .npy, .txt (whitespace) or .json; without it, the
config's ``init_method``: "global" (``global_init.global_register``: camera-frame points of the
exposed distal femur, any camera frame), "multi_start" (rotations up to 45 deg about the
identity: the points' frame roughly aligned with the model) or "fpfh" (Open3D FPFH + RANSAC).
Every result is judged by ``decision.decide`` (residual against the D415 noise expected at the
points, inliers, conditioning, extent; for "global" also ambiguity): ``ok`` in results.json is
true only when the solver flags no failure and the decision accepts, ``accepted`` and ``reasons``
say why. Prints and returns the pose with its fit figures, status messages and the decision.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# JAX/Open3D are imported inside the functions that need them, so add_args stays cheap to import.


class RegisterInputError(ValueError):
    """A points, init or model file that cannot be used."""


def add_args(sp):
    """Add --model, --points and --init to an argparse subparser."""
    sp.add_argument("--model", required=True, help="bone mesh (STL/PLY/OBJ, m or mm)")
    sp.add_argument("--points", required=True, help="points to register: PLY, or NPZ with 'points' [and 'weights'] (mm)")
    sp.add_argument("--init", default=None, help="initial 4x4 T_model_points (.npy/.txt/.json); default: automatic")


def load_points(path):
    """Points (N, 3) float32 and weights (N,) from a PLY or NPZ file."""
    path = Path(path)
    if not path.is_file():
        raise RegisterInputError(f"points file not found: {path}")
    if path.suffix.lower() == ".npz":
        z = np.load(path)
        if "points" not in z:
            raise RegisterInputError(f"{path}: NPZ needs a 'points' array (N, 3); has {list(z.keys())}")
        p = np.asarray(z["points"], np.float64)
        w = np.asarray(z["weights"], np.float64) if "weights" in z else np.ones(len(p))
    elif path.suffix.lower() == ".ply":
        import open3d as o3d

        p = np.asarray(o3d.io.read_point_cloud(str(path)).points, np.float64)
        w = np.ones(len(p))
    else:
        raise RegisterInputError(f"unsupported points format {path.suffix!r}: use .ply or .npz")
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise RegisterInputError(f"{path}: points must be a non-empty (N, 3) array, got {p.shape}")
    if w.shape != (len(p),):
        raise RegisterInputError(f"{path}: weights shape {w.shape} does not match {len(p)} points")
    return p.astype(np.float32), w.astype(np.float32)


def load_init(path):
    """A 4x4 transform from .npy, .json or a whitespace text file."""
    path = Path(path)
    if not path.is_file():
        raise RegisterInputError(f"init file not found: {path}")
    if path.suffix.lower() == ".npy":
        T = np.load(path)
    elif path.suffix.lower() == ".json":
        T = np.asarray(json.loads(path.read_text()), np.float64)
    else:
        T = np.loadtxt(path)
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise RegisterInputError(f"{path}: init must be a finite 4x4 homogeneous transform, got shape {T.shape}")
    return T


def icp_config(cfg):
    """ICPConfig from the config's ``icp`` block (keys as ICPConfig fields)."""
    from mreg.registration import icp

    return icp.ICPConfig(**{k: cfg.icp[k] for k in cfg.icp.keys()}) if cfg is not None and "icp" in cfg else icp.ICPConfig()


def global_config(cfg):
    """GlobalConfig from the config's ``global_init``, ``decision`` and ``icp`` blocks (keys as the fields)."""
    from mreg.registration import decision
    from mreg.registration import global_init

    g = global_init.GlobalConfig(**{k: cfg.global_init[k] for k in cfg.global_init.keys()}) if "global_init" in cfg else global_init.GlobalConfig()
    d = decision.DecisionConfig(**{k: cfg.decision[k] for k in cfg.decision.keys()}) if "decision" in cfg else decision.DecisionConfig()
    return g._replace(icp=icp_config(cfg), decision=d)


def run(cfg, out_dir, args):
    """Register ``args.points`` to ``args.model``; returns the results dict (the CLI writes it)."""
    import jax.numpy as jnp

    from mreg.config import UserError
    from mreg.registration import bone_model
    from mreg.registration import decision
    from mreg.registration import global_init
    from mreg.registration import icp
    from mreg.registration import init
    from mreg.registration import synthetic
    from mreg.io.mesh import MeshError

    try:
        pts, w = load_points(args.points)
        T_init = load_init(args.init) if args.init else None
        gcfg = global_config(cfg)
        fcfg = cfg.field
        model = bone_model.load_bone_model(args.model, voxel_mm=fcfg.voxel_mm, length_mm=fcfg.length_mm, margin_mm=fcfg.margin_mm,
                                  cache_dir=fcfg.cache_dir or None, region=fcfg.region)
    except (MeshError, RegisterInputError, TypeError) as e:
        raise UserError(str(e)) from e
    icfg = gcfg.icp
    init_method = cfg.init_method
    extra = {}
    if T_init is None and init_method == "global":
        try:
            g = global_init.global_register(model, pts, w, gcfg)
        except icp.RegistrationError as e:
            raise UserError(f"registration impossible: {e}") from e
        res, dec = g.icp, g.decision
        how = f"global ({g.n_hypotheses} hypotheses, best from {g.method}, {g.seconds:.2f} s)"
        extra = dict(cost_mm=g.cost_mm, runner_up_cost_mm=g.runner_up_cost_mm)
    else:
        pp, wp = icp.pad_points(pts, w)  # one compiled solver per size bucket
        P, W = jnp.asarray(pp), jnp.asarray(wp)
        if T_init is not None:
            res, how = icp.icp(model.field, P, W, jnp.asarray(T_init, jnp.float32), cfg=icfg), "from --init"
        elif init_method == "fpfh":
            T_g, _ = init.fpfh_ransac(pts[w > 0], model.distal_vertices)
            res = icp.icp(model.field, P, W, jnp.asarray(T_g, jnp.float32), cfg=icfg)
            how = "Open3D FPFH + RANSAC, then ICP"
        elif init_method == "multi_start":
            # rotations about the identity (points' frame roughly aligned with the model), the points'
            # centroid placed on the centroid of the distal 60 mm of the model
            ms = init.multi_start(model.field, P, W, cfg=icfg,
                                  model_centre=synthetic.distal_centre(model.mesh.vertices, axis=model.frame.mechanical_axis))
            res, how = ms.best, f"multi-start ({int(ms.scores.shape[0])} starts, best #{int(ms.index)})"
        else:
            raise UserError(f"init_method must be 'global', 'multi_start' or 'fpfh', got {init_method!r}")
        valid = w > 0
        noise = decision.expected_residual_mm(model.field, pts[valid], np.asarray(res.pose, np.float64))
        dec = decision.decide(res, noise, gcfg.decision)
    out = icp.summary(res, icfg)
    solver_ok = out["ok"]
    finite = lambda v: None if isinstance(v, float) and not np.isfinite(v) else v  # noqa: E731  (strict JSON)
    out.update(ok=bool(solver_ok and dec.accept), solver_ok=solver_ok, accepted=bool(dec.accept), reasons=list(dec.reasons),
               decision={k: finite(v) for k, v in dec.summary().items()}, initialisation=how, model=str(args.model),
               points=str(args.points), n_points=int(len(pts)), field_path=model.field_path,
               **{k: finite(v) for k, v in extra.items()})
    np.savetxt(Path(out_dir) / "T_model_points.txt", np.asarray(out["T_model_points"]))
    print("T_model_points =\n" + np.array2string(np.asarray(out["T_model_points"]), precision=4, suppress_small=True))
    print(f"fitness {out['fitness']:.3f}  rmse {out['rmse_mm']:.3f} mm (limit {dec.rms_limit_mm:.3f})  "
          f"inliers {out['n_inliers']}/{out['n_valid']}  iterations {out['iterations']}  converged {out['converged']}  "
          f"initialisation: {how}")
    print("ACCEPTED" if out["ok"] else "NOT ACCEPTED: " + "; ".join(dec.reasons or out["messages"]))
    return out
