"""The D415 device population on the twin: bias RMS across sessions, femur valid fraction, edge offset, time per frame.

    PYTHONPATH=. python experiments/bench_device.py --sessions 6 --frames 3 [--off] [--out DIR]

``--off`` measures today's single unit (``camera.device.population=False``). Prints one JSON
object (and writes results.json under ``--out``): ``bias_rms_mm_p10`` / ``_p90`` (at 500 mm,
across sessions), ``n_devices``, ``femur_valid_fraction_p10`` / ``_p50`` / ``_p90`` (valid femur
pixels over femur pixels, per frame), ``edge_offset_px_median`` (colour pixel shift of a point at
the frame's femur depth between the true and the reported depth-to-colour extrinsics) and
``time_per_frame_s_median`` (capture_frame, 640x360).
"""

import argparse
import json
import pathlib
import time

import numpy as np

from mreg.config import load_config
from mreg.io.frames import LABELS
from mreg.sim import capture
from mreg.sim.run import protocol_frames


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--off", action="store_true")
    ap.add_argument("--out", default="")
    ap.add_argument("--set", nargs="*", default=[])
    a = ap.parse_args(argv)
    over = [f"static.n_poses={a.frames}", "static.frames_per_pose=1", "tracker.probe_points=200"] + list(a.set)
    if a.off:
        over.append("camera.device.population=False")
    cfg = load_config("mreg/configs/simulate.py", over)
    has_device = "device" in cfg.camera
    bias, ids, fractions, times, offsets = [], [], [], [], []
    for s in range(a.sessions):
        b = capture.make_bench(cfg, s)
        unit = getattr(b, "device", None)
        if has_device and unit is not None:
            from mreg.sim import d415_device

            bias.append(d415_device.bias_rms_mm_at(unit, 500.0))
            ids.append(unit.unit_id)
        else:
            bias.append(float(b.noise_cfg.bias_rms_mm))
            ids.append(int(b.noise_cfg.device_seed))
        rc = capture.raycaster_for(b, np.eye(4))
        for i, spec in enumerate(protocol_frames(b, cfg)):
            t0 = time.perf_counter()
            f = capture.capture_frame(b, spec["T_world_cam"], spec["T_world_femur"], rng=np.random.default_rng([s, i]),
                                      raycaster=rc, timestamp_s=spec["timestamp_s"])
            times.append(time.perf_counter() - t0)
            fem = f["label"] == LABELS["femur"]
            if fem.sum() > 100:
                fractions.append(float((f["valid"] & fem).sum() / fem.sum()))
            if has_device and unit is not None and fem.any():
                z = float(np.median(f["xyz"][..., 2][f["valid"] & fem])) if (f["valid"] & fem).any() else 500.0
                offsets.append(d415_device.edge_offset_px(b.cam, unit, z))
    out = dict(sessions=a.sessions, frames_per_session=a.frames, off=a.off, n_devices=len(set(ids)),
               bias_rms_mm_p10=float(np.percentile(bias, 10)), bias_rms_mm_p90=float(np.percentile(bias, 90)),
               femur_valid_fraction_p10=float(np.percentile(fractions, 10)),
               femur_valid_fraction_p50=float(np.percentile(fractions, 50)),
               femur_valid_fraction_p90=float(np.percentile(fractions, 90)),
               edge_offset_px_median=float(np.median(offsets)) if offsets else 0.0,
               time_per_frame_s_median=float(np.median(times[1:] if len(times) > 1 else times)))
    print(json.dumps(out, indent=1))
    if a.out:
        p = pathlib.Path(a.out)
        p.mkdir(parents=True, exist_ok=True)
        (p / "results.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
