"""The wound's clutter and the capture views, measured: femur share of the 128 crop, femur centre
spread, hand coverage of the wound, build_scene time and triangles, over dataset-like sessions.

    PYTHONPATH=. python experiments/scene_view_stats.py --out DIR [--sessions 20 --poses 3 --tidy]

``--tidy``: the scene and views of before (scene.clutter False, 2 retractors, centred view at
300-700 mm). Labels come from the colour camera's ray cast (no D415 model); ``--frames N``
renders N full frames (capture_frame, 640x360) for the frame time. Writes DIR/results.json
and DIR/preview_SS_P.png for the first sessions.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from experiments.configs.dataset import get_config
from mreg.data.make import session_plan
from mreg.io.frames import LABELS
from mreg.sim import anatomy, capture, d415, motion, props, scene
from mreg.sim.leg import leg_axes
from mreg.sim.render import SceneRaycaster, render_view
from mreg.sim.view import femur_crop_share, view_kwargs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--sessions", type=int, default=20)
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--frames", type=int, default=0)
    ap.add_argument("--previews", type=int, default=4)
    ap.add_argument("--tidy", action="store_true")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = get_config()
    if a.tidy:
        cfg.scene.clutter, cfg.scene.n_retractors, cfg.scene.view = False, 2, "centred"
        cfg.distance_mm = (300.0, 700.0)
    shares, offsets, covers, build_s, tris, frame_s = [], [], [], [], [], []
    tibia_px, patella_px = [], []
    for s in range(a.sessions):
        flexion, exposure = session_plan(cfg, s)
        knee = anatomy.assemble_knee(flexion_deg=flexion, side=cfg.knee.side, patella=cfg.knee.patella)
        t0 = time.perf_counter()
        parts = scene.build_scene(knee, exposure=exposure, n_retractors=int(cfg.scene.n_retractors),
                                  seed=int(cfg.seed) * 1000 + s, clutter=cfg.scene, clutter_key=(int(cfg.seed), s))
        build_s.append(time.perf_counter() - t0)
        tris.append(scene.scene_triangle_count(parts))
        gloves = [p.mesh for p in parts if p.material == "glove" or p.name.endswith("_sleeve")]
        if gloves and not a.tidy:
            w = props.wound_from_parts(parts)
            covers.append(props.wound_coverage(w, gloves))
        elif not a.tidy:
            covers.append(0.0)
        bench = capture.make_bench(cfg, s, flexion_deg=flexion, exposure=exposure) if (a.frames and s == 0) else None
        cam = d415.d415(int(cfg.camera.width), int(cfg.camera.height))
        fake = type("B", (), {"cam": cam, "session": s})
        fr, ax = knee.femur_frame, leg_axes(knee)
        poses = motion.static_protocol(a.poses, 1, fr.distal_centre, rng=np.random.default_rng([int(cfg.seed), s, 11]),
                                       distance_range_mm=tuple(cfg.distance_mm), cone_deg=float(cfg.cone_deg),
                                       up_world=ax.up, image_up_world=ax.thigh_up, **view_kwargs(cfg, fake))
        rc = SceneRaycaster(parts)
        W, H = int(cfg.camera.width), int(cfg.camera.height)
        for i, p in enumerate(poses):
            r = render_view(rc, cam.K_colour, p["T_world_cam"], W, H, fields=("label", "normal_cam", "normal_scene", "material"))
            m = r["label"] == LABELS["femur"]
            tibia_px.append(int((r["label"] == LABELS["tibia"]).sum()))
            patella_px.append(int((r["label"] == LABELS["patella"]).sum()))
            if m.any():
                rr, cc = np.nonzero(m)
                c = np.array([rr.mean(), cc.mean()])
                shares.append(femur_crop_share(r["label"], c))
                offsets.append(c - [(H - 1) / 2, (W - 1) / 2])
            else:
                shares.append(0.0)
            if s < a.previews and i == 0:
                import cv2

                from mreg.sim.shading import shade_rgb

                rgb = shade_rgb(r, p["T_world_cam"], seed=s)
                cv2.imwrite(str(out / f"preview_{s:02d}_{i}.png"), rgb[..., ::-1])
        if bench is not None:
            rcb = capture.raycaster_for(bench, np.eye(4))
            for i, p in enumerate(poses[: a.frames]):
                t0 = time.perf_counter()
                capture.capture_frame(bench, p["T_world_cam"], np.eye(4), rng=np.random.default_rng(i), raycaster=rcb)
                frame_s.append(time.perf_counter() - t0)
    shares, offsets = np.array(shares), np.array(offsets)
    res = {
        "tidy": bool(a.tidy), "n_sessions": a.sessions, "poses_per_session": a.poses,
        "femur_crop_share_mean": float(shares.mean()), "femur_crop_share_p10": float(np.percentile(shares, 10)),
        "femur_crop_share_p90": float(np.percentile(shares, 90)),
        "femur_centre_sd_px": offsets.std(0).tolist(), "femur_centre_max_abs_px": np.abs(offsets).max(0).tolist(),
        "femur_centre_p90_abs_px": np.percentile(np.abs(offsets), 90, axis=0).tolist(),
        "hand_wound_cover_mean": float(np.mean(covers)) if covers else None,
        "hand_wound_cover_max": float(np.max(covers)) if covers else None,
        "hand_wound_cover_mean_with_hands": float(np.mean([c for c in covers if c > 0])) if any(covers) else None,
        "sessions_with_hands": int(sum(c > 0 for c in covers)),
        "tibia_px_mean": float(np.mean(tibia_px)), "patella_px_mean": float(np.mean(patella_px)),
        "views_with_patella": float(np.mean(np.array(patella_px) > 50)),
        "build_scene_s_mean": float(np.mean(build_s)), "triangles_mean": float(np.mean(tris)),
        "triangles_max": int(np.max(tris)), "frame_s": frame_s,
    }
    (out / "results.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
