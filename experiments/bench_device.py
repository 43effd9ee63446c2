"""The D415 device population on the twin: bias RMS across sessions, femur valid fraction, edge offset, time per frame.

    PYTHONPATH=. python experiments/bench_device.py --out DIR [--config.sessions=6 --config.frames=3] [--config.off=True]

``off`` measures today's single unit (``camera.device.population=False``); ``sim`` is the twin's
simulate config (``--config.sim.KEY=VALUE``). Prints one JSON object and writes DIR/results.json:
``bias_rms_mm_p10`` / ``_p90`` (at 500 mm, across sessions), ``n_devices``,
``femur_valid_fraction_p10`` / ``_p50`` / ``_p90`` (valid femur pixels over femur pixels, per
frame), ``edge_offset_px_median`` (colour pixel shift of a point at the frame's femur depth
between the true and the reported depth-to-colour extrinsics) and ``time_per_frame_s_median``
(capture_frame, 640x360).
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

from mreg.cli import script_main
from mreg.io.frames import LABELS
from mreg.sim import capture
from mreg.sim.run import protocol_frames

CONFIG = Path(__file__).parent / "configs" / "bench_device.py"


def main(cfg, out_dir):
    sim = cfg.sim.copy_and_resolve_references()
    sim.static.n_poses = int(cfg.frames)
    if cfg.off:
        sim.camera.device.population = False
    has_device = "device" in sim.camera
    bias, ids, fractions, times, offsets = [], [], [], [], []
    for s in range(int(cfg.sessions)):
        b = capture.make_bench(sim, s)
        unit = getattr(b, "device", None)
        if has_device and unit is not None:
            from mreg.sim import d415_device

            bias.append(d415_device.bias_rms_mm_at(unit, 500.0))
            ids.append(unit.unit_id)
        else:
            bias.append(float(b.noise_cfg.bias_rms_mm))
            ids.append(int(b.noise_cfg.device_seed))
        rc = capture.raycaster_for(b, np.eye(4))
        for i, spec in enumerate(protocol_frames(b, sim)):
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
    out = dict(sessions=int(cfg.sessions), frames_per_session=int(cfg.frames), off=bool(cfg.off), n_devices=len(set(ids)),
               bias_rms_mm_p10=float(np.percentile(bias, 10)), bias_rms_mm_p90=float(np.percentile(bias, 90)),
               femur_valid_fraction_p10=float(np.percentile(fractions, 10)),
               femur_valid_fraction_p50=float(np.percentile(fractions, 50)),
               femur_valid_fraction_p90=float(np.percentile(fractions, 90)),
               edge_offset_px_median=float(np.median(offsets)) if offsets else 0.0,
               time_per_frame_s_median=float(np.median(times[1:] if len(times) > 1 else times)))
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    sys.exit(script_main(main, CONFIG, description=__doc__))
