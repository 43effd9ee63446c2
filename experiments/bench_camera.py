"""Timing of the D415 model (mreg/sim/d415.py, d415_noise.py, d415_invalid.py) at 1280x720 and 640x360.

    python experiments/bench_camera.py --out runs/bench_camera [--config.repeats=10]

Writes DIR/results.json: median wall (and process-CPU) milliseconds per call of apply_depth_noise, the invalid
masks (without and with an Open3D visibility test from the right imager), flying pixels,
align_depth_to_colour and the whole capture_depth, on a plane with a box occluder.
Target: align < 30 ms at 1280x720.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import numpy as np
import open3d as o3d

from mreg.cli import script_main  # noqa: E402
from mreg.sim import d415, d415_invalid, d415_noise  # noqa: E402

CONFIG = Path(__file__).parent / "configs" / "bench_camera.py"


def scene_plane_box():
    s = o3d.t.geometry.RaycastingScene()
    for lo, hi in (((-1500, -1500, 700), (1500, 1500, 710)), ((-60, -60, 450), (60, 60, 520))):
        m = o3d.geometry.TriangleMesh.create_box(*np.subtract(hi, lo))
        m.translate(np.asarray(lo, float))
        s.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return s


def render(scene, cam):
    H, W, K = cam.depth.height, cam.depth.width, cam.K_depth
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    r = scene.cast_rays(o3d.core.Tensor(np.concatenate([np.zeros((H, W, 3)), d], -1).astype(np.float32)))
    t = r["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0).astype(np.float32), r["primitive_normals"].numpy()


def visible_fn_of(scene, tol_mm=1.0):
    def visible(origin, points):
        d = points - origin[None]
        rays = np.concatenate([np.broadcast_to(origin, d.shape), d], -1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return t >= 1.0 - tol_mm / np.linalg.norm(d, axis=-1)
    return visible


def median_ms(fn, repeats):
    """(median wall ms, median process-CPU ms) of fn() after one warm-up call."""
    fn()  # warm caches (bias field, ray tables)
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return float(np.median(wall)), float(np.median(cpu))


def main(cfg, out_dir):
    repeats = int(cfg.repeats)
    scene = scene_plane_box()
    vis = visible_fn_of(scene)
    results = {"platform": platform.platform(), "processor": platform.processor(), "repeats": repeats, "modes": {}}
    for w, h in ((1280, 720), (640, 360)):
        cam = d415.d415(w, h)
        depth, normals = render(scene, cam)
        rng = np.random.default_rng(0)
        light = np.array([100.0, -300.0, 0.0])
        spec = np.full(depth.shape, 0.8, np.float32)
        cfg = d415_noise.default_noise_config()
        r = {
            "apply_depth_noise_ms": median_ms(lambda: d415_noise.apply_depth_noise(depth, cam, rng, cfg), repeats),
            "invalid_masks_no_visibility_ms": median_ms(
                lambda: d415_invalid.invalid_masks(depth, normals, cam, None, rng, cfg, spec, light), repeats),
            "invalid_masks_with_open3d_visibility_ms": median_ms(
                lambda: d415_invalid.invalid_masks(depth, normals, cam, vis, rng, cfg, spec, light), repeats),
            "flying_pixels_ms": median_ms(lambda: d415_invalid.flying_pixels(depth, rng, cfg), repeats),
            "align_depth_to_colour_ms": median_ms(lambda: d415.align_depth_to_colour(depth, cam), repeats),
            "capture_depth_with_open3d_visibility_ms": median_ms(
                lambda: d415.capture_depth(depth, normals, None, cam, vis, rng, cfg, light), repeats),
        }
        results["modes"][f"{w}x{h}"] = {k: round(v[0], 2) for k, v in r.items()}
        results["modes"][f"{w}x{h}"].update({k.replace("_ms", "_cpu_ms"): round(v[1], 2) for k, v in r.items()})
        print(f"{w}x{h}: " + ", ".join(f"{k}={v[0]:.1f} (cpu {v[1]:.1f})" for k, v in r.items()))
    results["load_average"] = list(os.getloadavg())
    results["cpu_count"] = os.cpu_count()
    results["align_1280x720_under_30ms"] = results["modes"]["1280x720"]["align_depth_to_colour_ms"] < 30.0
    return results


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
