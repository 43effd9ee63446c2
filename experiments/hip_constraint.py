"""How much does the hip-centre constraint reduce the rotation error of a weakly constrained registration?

1. Hip centre without markers: the leg is moved about the hip (``hip_poses`` poses, up to +-25 deg),
   the femur pose is tracked with noise, and the hip centre is estimated by pivot calibration.
2. Registration of small, noisy, biased views of the distal femur (a 35 mm patch, 1 mm depth
   noise, a depth tilt bias across the image) from tracking-like initial poses, with and without
   the prior pulling T @ hip_centre_cam to the model's femoral head centre.
Writes DIR/results.json, DIR/config.json and DIR/hip_constraint.png.

    python experiments/hip_constraint.py --out runs/hip_constraint [--config.trials=30 ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mreg.cli import script_main

CONFIG = Path(__file__).parent / "configs" / "hip_constraint.py"


def about_hip(T_cf0, h_cam, w):
    """T_cf0 turned by the rotation vector w (rad) about the hip centre h_cam (camera frame)."""
    from mreg.geometry import se3

    R = np.asarray(se3.so3_exp(w), np.float64)
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = h_cam - R @ h_cam
    return D @ T_cf0


def hip_from_leg_motion(cfg, T_cf0, h_cam, rng):
    """(pivot-calibration estimate, its error in mm) from ``hip_poses`` noisy tracked leg poses about the hip."""
    from mreg.geometry import se3
    from mreg.registration import hip

    poses = [about_hip(T_cf0, h_cam, np.radians(25.0) * rng.uniform(-1, 1, 3)) for _ in range(int(cfg.hip_poses))]
    noisy = [T @ np.asarray(se3.exp(np.concatenate([float(cfg.track_noise_mm) * rng.standard_normal(3),
                                                     np.radians(float(cfg.track_noise_deg)) * rng.standard_normal(3)])))
             for T in poses]
    est = hip.estimate_hip_centre(np.stack(noisy))
    return est, float(np.linalg.norm(est.centre_cam - h_cam))


def weak_views(cfg, mesh, field, prior, T_cf0, h_cam, rng):
    """Rows (errors in mm at the distal centre and deg) of each weak view registered without and with the prior."""
    from mreg.registration import icp
    from mreg.registration import synthetic

    c = synthetic.distal_centre(mesh.vertices)
    icp_cfg = icp.ICPConfig(max_iterations=60)
    rows = []
    for k in range(int(cfg.trials)):
        T_cam_femur = about_hip(T_cf0, h_cam, np.radians(10.0) * rng.uniform(-1, 1, 3))
        pts, _ = synthetic.partial_view(mesh, np.linalg.inv(T_cam_femur), n_points=int(cfg.points), noise_mm=float(cfg.noise_mm),
                                distal_mm=float(cfg.patch_mm), seed=int(cfg.seed) + k)
        pts = pts.copy()
        pts[:, 2] += float(cfg.tilt) * (pts[:, 0] - pts[:, 0].mean())  # depth bias (a tilt across the image)
        T_true = np.linalg.inv(T_cam_femur)
        T0 = jnp.asarray(synthetic.perturb(T_true, np.radians(3.0), 3.0, c, rng), jnp.float32)
        P = jnp.asarray(pts, jnp.float32)
        free = icp.icp(field, P, None, T0, cfg=icp_cfg)
        held = icp.icp(field, P, None, T0, prior=prior, cfg=icp_cfg)
        e_f = synthetic.pose_error(np.asarray(free.pose), T_true, c)
        e_h = synthetic.pose_error(np.asarray(held.pose), T_true, c)
        rows.append(dict(free_mm=e_f[0], free_deg=e_f[1], hip_mm=e_h[0], hip_deg=e_h[1]))
    return rows


def plot(cfg, rows, hip_err, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arr = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    fig, ax = plt.subplots(1, 2, figsize=(9, 4))
    ax[0].boxplot([arr["free_deg"], arr["hip_deg"]], tick_labels=["ICP", "ICP + hip prior"])
    ax[0].set_ylabel("rotation error (deg)")
    ax[1].boxplot([arr["free_mm"], arr["hip_mm"]], tick_labels=["ICP", "ICP + hip prior"])
    ax[1].set_ylabel("error at the distal centre (mm)")
    fig.suptitle(f"{cfg.patch_mm:.0f} mm patch, {cfg.noise_mm} mm noise, tilt {cfg.tilt}; hip estimate off by {hip_err:.1f} mm")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(cfg, out_dir):
    from mreg.registration.field import cached_field
    from mreg.registration import hip
    from mreg.registration import synthetic
    from mreg.sim.anatomy import load_bone

    rng = np.random.default_rng(int(cfg.seed))
    mesh = load_bone("femur")
    field, _ = cached_field(mesh, cache_dir=cfg.cache_dir or None)
    head, head_r = hip.femoral_head_centre(mesh.vertices)
    c = synthetic.distal_centre(mesh.vertices)
    T_cf0 = np.linalg.inv(synthetic.anterior_inferior_camera(mesh.vertices))
    h_cam = T_cf0[:3, :3] @ head + T_cf0[:3, 3]
    est, hip_err = hip_from_leg_motion(cfg, T_cf0, h_cam, rng)
    prior = hip.hip_prior(est, head, sigma_mm=max(2.0, hip_err))  # generous sigma: the estimate is not exact
    rows = weak_views(cfg, mesh, field, prior, T_cf0, h_cam, rng)
    arr = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    results = {
        "hip_centre_estimate_error_mm": hip_err, "hip_centre_rms_mm": est.rms_mm, "hip_poses": int(cfg.hip_poses),
        "femoral_head_radius_mm": head_r, "hip_to_distal_mm": float(np.linalg.norm(head - c)),
        "prior_sigma_mm": max(2.0, hip_err),
        "rotation_error_deg_median_free": float(np.median(arr["free_deg"])),
        "rotation_error_deg_median_hip": float(np.median(arr["hip_deg"])),
        "rotation_error_deg_p90_free": float(np.quantile(arr["free_deg"], 0.9)),
        "rotation_error_deg_p90_hip": float(np.quantile(arr["hip_deg"], 0.9)),
        "translation_error_mm_median_free": float(np.median(arr["free_mm"])),
        "translation_error_mm_median_hip": float(np.median(arr["hip_mm"])),
        "rotation_error_reduction": float(1 - np.median(arr["hip_deg"]) / np.median(arr["free_deg"])),
        "rows": rows,
    }
    plot(cfg, rows, hip_err, Path(out_dir) / "hip_constraint.png")
    print(json.dumps({k: v for k, v in results.items() if k != "rows"}, indent=2, default=float))
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
