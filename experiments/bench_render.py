"""Timing of the scene renderer and the RGB shader: python experiments/bench_render.py --out DIR [--config.repeats=7].

Builds the default surgical scene (assemble_knee at 30 deg flexion, exposure 0.7) and an anterior
view 400 mm away. Times (median and best ms after a warm-up):
- Open3D's bare ``cast_rays`` on the same 1280x720 rays (the floor for any renderer);
- ``render_view`` depth-only (``fields=()``) and with every field, at 1280x720 and 640x360;
- one D415 frame's two views (depth imager with the fields the noise model needs, plus the
  colour camera 15 mm beside it with the fields the shader needs) in ONE ``render_views`` cast,
  and the same as two ``render_view`` calls;
- ``shade_rgb`` at both sizes.
Writes DIR/results.json with those, the triangle count, OPENBLAS_NUM_THREADS and the load average
(the machine may be shared: compare runs only at similar load).
"""

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mreg.cli import script_main  # noqa: E402
from mreg.geometry.camera import intrinsics_matrix  # noqa: E402
from mreg.geometry.se3_np import look_at  # noqa: E402
from mreg.sim.anatomy import assemble_knee  # noqa: E402
from mreg.sim.render import SceneRaycaster, render_view, render_views  # noqa: E402
from mreg.sim.leg import leg_axes  # noqa: E402
from mreg.sim.scene import build_scene, scene_triangle_count  # noqa: E402
from mreg.sim.shading import shade_rgb  # noqa: E402

DEPTH_FIELDS = ("normal_cam", "material")  # what the D415 noise model reads
COLOUR_FIELDS = ("normal_cam", "normal_scene", "material", "label")  # labels + shading
RGB_OFFSET_MM = 15.0  # colour camera beside the depth imager (+x)
CONFIG = Path(__file__).parent / "configs" / "bench_render.py"


def timed(f, repeats, warmup=1):
    for _ in range(warmup):
        out = f()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(1000 * (time.perf_counter() - t))
    return out, {"best_ms": round(min(ts), 2), "median_ms": round(float(np.median(ts)), 2)}


def main(cfg, out_dir):
    import open3d as o3d

    from mreg.sim.render import _view_rays

    repeats = int(cfg.repeats)
    knee = assemble_knee(flexion_deg=30.0, side="right")
    t = time.perf_counter()
    parts = build_scene(knee, exposure=0.7)
    build_ms = 1000 * (time.perf_counter() - t)
    rc = SceneRaycaster(parts)
    ax = leg_axes(knee)
    target = np.asarray(knee.landmarks["trochlea"])
    T = look_at(target + 400.0 * ax.up, target, ax.thigh_up)
    T_rgb = T.copy()
    T_rgb[:3, 3] += RGB_OFFSET_MM * T[:3, 0]
    res = {"triangles": scene_triangle_count(parts), "build_scene_ms": round(build_ms, 1),
           "cpu_count": os.cpu_count(), "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
           "repeats": repeats, "loadavg_before": os.getloadavg()}
    for W, H, f in ((1280, 720, 920.0), (640, 360, 460.0)):
        K = intrinsics_matrix(f, f, (W - 1) / 2, (H - 1) / 2)
        K_rgb = intrinsics_matrix(0.99 * f, 0.99 * f, (W - 1) / 2 + 3.0, (H - 1) / 2 - 2.0)
        render_view(rc, K, T, W, H)  # Open3D builds its BVH on the first cast
        rays = np.empty((W * H, 6), np.float32)
        _view_rays(rc, K, T, W, H, rays)
        tensor = o3d.core.Tensor.from_numpy(rays)
        _, res[f"cast_rays_raw_{W}x{H}"] = timed(lambda: rc.open3d_scene.cast_rays(tensor), repeats)
        _, res[f"render_depth_only_{W}x{H}"] = timed(lambda: render_view(rc, K, T, W, H, fields=()), repeats)
        r, res[f"render_all_fields_{W}x{H}"] = timed(lambda: render_view(rc, K, T, W, H), repeats)
        views = [(K, T, W, H), (K_rgb, T_rgb, W, H)]
        (rd, rr), res[f"render_two_cameras_one_cast_{W}x{H}"] = timed(
            lambda: render_views(rc, views, fields=[DEPTH_FIELDS, COLOUR_FIELDS]), repeats)
        _, res[f"render_two_cameras_two_casts_{W}x{H}"] = timed(
            lambda: (render_view(rc, K, T, W, H, fields=DEPTH_FIELDS), render_view(rc, K_rgb, T_rgb, W, H, fields=COLOUR_FIELDS)),
            repeats)
        _, res[f"shade_{W}x{H}"] = timed(lambda: shade_rgb(rr, T_rgb, seed=1), repeats)
        res[f"hit_fraction_{W}x{H}"] = round(float(r["hit"].mean()), 3)
    res["loadavg_after"] = os.getloadavg()
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
