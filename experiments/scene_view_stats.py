"""The wound's clutter and the capture views, measured: femur share of the 128 crop, femur centre
spread, hand coverage of the wound, build_scene time and triangles, over dataset-like sessions.

    PYTHONPATH=. python experiments/scene_view_stats.py --out DIR [--config.sessions=20 --config.poses=3 --config.tidy=True]

``tidy``: the scene and views of before (scene.clutter False, 2 retractors, centred view at
300-700 mm). Labels come from the colour camera's ray cast (no D415 model); ``frames = N``
renders N full frames (capture_frame, 640x360) for the frame time. Writes DIR/results.json,
DIR/config.json and DIR/preview_SS_P.png for the first ``previews`` sessions.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.config import load_config
from mreg.configs import CONFIGS_DIR
from mreg.data.make import session_plan
from mreg.io.frames import LABELS
from mreg.sim import anatomy, capture, d415, motion, props, scene
from mreg.sim.leg import leg_axes
from mreg.sim.render import SceneRaycaster, render_view
from mreg.sim.view import femur_crop_share, view_kwargs

CONFIG = Path(__file__).parent / "configs" / "scene_view_stats.py"


def dataset_config(tidy):
    """mreg/configs/dataset.py, with the scene and views of before when ``tidy``."""
    cfg = load_config(CONFIGS_DIR / "dataset.py")
    if tidy:
        cfg.scene.clutter, cfg.scene.n_retractors, cfg.scene.view = False, 2, "centred"
        cfg.distance_mm = (300.0, 700.0)
    return cfg


def session_scene(cfg, s, tidy, stats):
    """(knee, scene parts, flexion deg, exposure) of session s; appends its build time, triangles and hand cover of
    the wound to ``stats``."""
    flexion, exposure = session_plan(cfg, s)
    knee = anatomy.assemble_knee(flexion_deg=flexion, side=cfg.knee.side, patella=cfg.knee.patella)
    t0 = time.perf_counter()
    parts = scene.build_scene(knee, exposure=exposure, n_retractors=int(cfg.scene.n_retractors),
                              seed=int(cfg.seed) * 1000 + s, clutter=cfg.scene, clutter_key=(int(cfg.seed), s))
    stats["build_s"].append(time.perf_counter() - t0)
    stats["tris"].append(scene.scene_triangle_count(parts))
    gloves = [p.mesh for p in parts if p.material == "glove" or p.name.endswith("_sleeve")]
    if gloves and not tidy:
        stats["covers"].append(props.wound_coverage(props.wound_from_parts(parts), gloves))
    elif not tidy:
        stats["covers"].append(0.0)
    return knee, parts, flexion, exposure


def session_poses(cfg, s, knee, n_poses):
    """The session's camera poses (static protocol, the dataset's view settings)."""
    cam = d415.d415(int(cfg.camera.width), int(cfg.camera.height))
    fake = type("B", (), {"cam": cam, "session": s})
    fr, ax = knee.femur_frame, leg_axes(knee)
    poses = motion.static_protocol(n_poses, 1, fr.distal_centre, rng=np.random.default_rng([int(cfg.seed), s, 11]),
                                   distance_range_mm=tuple(cfg.distance_mm), cone_deg=float(cfg.cone_deg),
                                   up_world=ax.up, image_up_world=ax.thigh_up, **view_kwargs(cfg, fake))
    return cam, poses


def measure_views(cfg, s, parts, cam, poses, n_previews, out_dir, stats):
    """Femur crop share, femur centre offset and tibia / patella pixels of each view's colour ray cast, into ``stats``."""
    rc = SceneRaycaster(parts)
    W, H = int(cfg.camera.width), int(cfg.camera.height)
    for i, p in enumerate(poses):
        r = render_view(rc, cam.K_colour, p["T_world_cam"], W, H, fields=("label", "normal_cam", "normal_scene", "material"))
        m = r["label"] == LABELS["femur"]
        stats["tibia_px"].append(int((r["label"] == LABELS["tibia"]).sum()))
        stats["patella_px"].append(int((r["label"] == LABELS["patella"]).sum()))
        if m.any():
            rr, cc = np.nonzero(m)
            c = np.array([rr.mean(), cc.mean()])
            stats["shares"].append(femur_crop_share(r["label"], c))
            stats["offsets"].append(c - [(H - 1) / 2, (W - 1) / 2])
        else:
            stats["shares"].append(0.0)
        if s < n_previews and i == 0:
            import cv2

            from mreg.sim.shading import shade_rgb

            rgb = shade_rgb(r, p["T_world_cam"], seed=s)
            cv2.imwrite(str(Path(out_dir) / f"preview_{s:02d}_{i}.png"), rgb[..., ::-1])


def frame_seconds(cfg, s, flexion, exposure, poses):
    """Seconds of capture_frame for each of the poses (the session's full bench)."""
    bench = capture.make_bench(cfg, s, flexion_deg=flexion, exposure=exposure)
    rcb = capture.raycaster_for(bench, np.eye(4))
    seconds = []
    for i, p in enumerate(poses):
        t0 = time.perf_counter()
        capture.capture_frame(bench, p["T_world_cam"], np.eye(4), rng=np.random.default_rng(i), raycaster=rcb)
        seconds.append(time.perf_counter() - t0)
    return seconds


def summarise(cfg, stats):
    shares, offsets, covers = np.array(stats["shares"]), np.array(stats["offsets"]), stats["covers"]
    tibia_px, patella_px = stats["tibia_px"], stats["patella_px"]
    return {
        "tidy": bool(cfg.tidy), "n_sessions": int(cfg.sessions), "poses_per_session": int(cfg.poses),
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
        "build_scene_s_mean": float(np.mean(stats["build_s"])), "triangles_mean": float(np.mean(stats["tris"])),
        "triangles_max": int(np.max(stats["tris"])), "frame_s": stats["frame_s"],
    }


def main(cfg, out_dir):
    dcfg = dataset_config(bool(cfg.tidy))
    stats = {k: [] for k in ("shares", "offsets", "covers", "build_s", "tris", "frame_s", "tibia_px", "patella_px")}
    for s in range(int(cfg.sessions)):
        knee, parts, flexion, exposure = session_scene(dcfg, s, bool(cfg.tidy), stats)
        cam, poses = session_poses(dcfg, s, knee, int(cfg.poses))
        measure_views(dcfg, s, parts, cam, poses, int(cfg.previews), out_dir, stats)
        if cfg.frames and s == 0:
            stats["frame_s"] += frame_seconds(dcfg, s, flexion, exposure, poses[: int(cfg.frames)])
    res = summarise(cfg, stats)
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
