"""Perfect-mask registration error on the device population against today's single unit.

    PYTHONPATH=. python experiments/device_registration.py --sessions 6 --frames 2 [--out DIR]

Each frame's valid femur pixels (the ground-truth label: a perfect mask, every 2nd row and
column) are registered to the bench's own femur (``load_bone_model``, 1 mm field) with the
tracking ICP (Huber kernel) from the true pose offset by 3 mm / 3 deg; errors at the femur's
anatomical origin (``pose_errors``). The same sessions, poses and frame seeds with
``camera.device.population`` True (the drawn units, with ``--set`` overrides) and False (today's unit). Prints and writes
results.json: per setting the median and p90 translation (mm) and rotation (deg) errors.
"""

import argparse
import json
import pathlib

import numpy as np


def _offset(rng, mm, deg):
    from mreg.geometry.se3_np import so3_exp

    T = np.eye(4)
    axis = rng.standard_normal(3)
    T[:3, :3] = so3_exp(np.radians(deg) * axis / np.linalg.norm(axis))
    d = rng.standard_normal(3)
    T[:3, 3] = mm * d / np.linalg.norm(d)
    return T


def main(argv=None):
    import jax.numpy as jnp

    from mreg.config import load_config
    from mreg.geometry.pose_error import pose_errors
    from mreg.io.frames import LABELS
    from mreg.registration import bone_model as B, icp as I
    from mreg.sim import capture
    from mreg.sim.run import protocol_frames

    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--out", default="")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides for the population run, e.g. "
                    "'camera.device.extrinsic_rot_err_deg=(0.0,0.0)'")
    a = ap.parse_args(argv)
    cfg_icp = I.ICPConfig(kernel="huber")
    results = {}
    model = None
    for population in (False, True):
        over = [f"static.n_poses={a.frames}", "static.frames_per_pose=1", "tracker.probe_points=200",
                f"camera.device.population={population}"] + (list(a.set) if population else [])
        cfg = load_config("experiments/configs/simulate.py", over)
        errs = []
        for s in range(a.sessions):
            b = capture.make_bench(cfg, s)
            if model is None:
                model = B.load_bone_model(b.knee.meshes["femur"])
            rc = capture.raycaster_for(b, np.eye(4))
            for i, spec in enumerate(protocol_frames(b, cfg)):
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
                r = I.icp(model.field, jnp.asarray(pts), None, jnp.asarray(T0, jnp.float32), cfg=cfg_icp)
                T_est_cam_femur = np.linalg.inv(np.asarray(r.pose, np.float64))
                e = pose_errors(T_est_cam_femur, f["T_cam_femur"], b.knee.femur_frame)
                errs.append((float(e["translation_mm"]), float(e["rotation_deg"])))
                if a.verbose:
                    print(population, s, i, len(pts), int(r.status), round(errs[-1][0], 2), round(errs[-1][1], 2), flush=True)
        e = np.array(errs)
        key = "population" if population else "single_unit"
        results[key] = dict(n=len(e), translation_mm_median=float(np.median(e[:, 0])),
                            translation_mm_p90=float(np.percentile(e[:, 0], 90)),
                            rotation_deg_median=float(np.median(e[:, 1])), rotation_deg_p90=float(np.percentile(e[:, 1], 90)))
    print(json.dumps(results, indent=1))
    if a.out:
        p = pathlib.Path(a.out)
        p.mkdir(parents=True, exist_ok=True)
        (p / "results.json").write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
