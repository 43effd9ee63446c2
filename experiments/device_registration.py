"""Perfect-mask registration error on the device population against today's single unit.

    PYTHONPATH=. python experiments/device_registration.py --out DIR [--config.sessions=6 --config.frames=2]
        [--config.population_device.extrinsic_rot_err_deg="(0.0,0.0)"]

Each frame's valid femur pixels (the ground-truth label: a perfect mask, every 2nd row and
column) are registered to the bench's own femur (``load_bone_model``, 1 mm field) with the
tracking ICP (Huber kernel) from the true pose offset by 3 mm / 3 deg; errors at the femur's
anatomical origin (``pose_errors``). The same sessions, poses and frame seeds with
``population_device`` as ``camera.device`` (the drawn units) and with ``camera.device.population``
False (today's unit). Prints and writes DIR/results.json: per setting the median and p90
translation (mm) and rotation (deg) errors.
"""

import json
import sys
from pathlib import Path

import numpy as np

from mreg.cli import script_main

CONFIG = Path(__file__).parent / "configs" / "device_registration.py"


def _offset(rng, mm, deg):
    from mreg.geometry.se3_np import so3_exp

    T = np.eye(4)
    axis = rng.standard_normal(3)
    T[:3, :3] = so3_exp(np.radians(deg) * axis / np.linalg.norm(axis))
    d = rng.standard_normal(3)
    T[:3, 3] = mm * d / np.linalg.norm(d)
    return T


def sim_config(cfg, population):
    """The simulate config of one run: ``frames`` poses per session, the population's or the single unit."""
    sim = cfg.sim.copy_and_resolve_references()
    sim.static.n_poses = int(cfg.frames)
    if population:
        sim.camera.device = cfg.population_device.copy_and_resolve_references()
    else:
        sim.camera.device.population = False
    return sim


def registration_errors(cfg, sim, model, population):
    """([(translation mm, rotation deg)] of every frame's perfect-mask registration, the femur model).

    ``model``: the femur's BoneModel, or None to load it from session 0's bench."""
    import jax.numpy as jnp

    from mreg.geometry.pose_error import pose_errors
    from mreg.io.frames import LABELS
    from mreg.registration import bone_model, icp
    from mreg.sim import capture
    from mreg.sim.run import protocol_frames

    cfg_icp = icp.ICPConfig(kernel="huber")
    errs = []
    for s in range(int(cfg.sessions)):
        b = capture.make_bench(sim, s)
        if model is None:
            model = bone_model.load_bone_model(b.knee.meshes["femur"])
        rc = capture.raycaster_for(b, np.eye(4))
        for i, spec in enumerate(protocol_frames(b, sim)):
            f = capture.capture_frame(b, spec["T_world_cam"], spec["T_world_femur"], rng=np.random.default_rng([s, i]),
                                      raycaster=rc, timestamp_s=spec["timestamp_s"])
            sel = f["valid"] & (f["label"] == LABELS["femur"])
            sel[1::2] = False
            sel[:, 1::2] = False
            pts = f["xyz"][sel].astype(np.float32)
            if len(pts) < 200:
                continue
            T_true = np.linalg.inv(f["T_cam_femur"])  # T_model_points
            T0 = _offset(np.random.default_rng([s, i, 5]), 3.0, 3.0) @ T_true
            r = icp.icp(model.field, jnp.asarray(pts), None, jnp.asarray(T0, jnp.float32), cfg=cfg_icp)
            T_est_cam_femur = np.linalg.inv(np.asarray(r.pose, np.float64))
            e = pose_errors(T_est_cam_femur, f["T_cam_femur"], b.knee.femur_frame)
            errs.append((float(e["translation_mm"]), float(e["rotation_deg"])))
            if cfg.verbose:
                print(population, s, i, len(pts), int(r.status), round(errs[-1][0], 2), round(errs[-1][1], 2), flush=True)
    return errs, model


def main(cfg, out_dir):
    results = {}
    model = None
    for population in (False, True):
        errs, model = registration_errors(cfg, sim_config(cfg, population), model, population)
        e = np.array(errs)
        key = "population" if population else "single_unit"
        results[key] = dict(n=len(e), translation_mm_median=float(np.median(e[:, 0])),
                            translation_mm_p90=float(np.percentile(e[:, 0], 90)),
                            rotation_deg_median=float(np.median(e[:, 1])), rotation_deg_p90=float(np.percentile(e[:, 1], 90)))
    print(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
