"""``mreg track --config.output.viewer=rerun``: the run logged with rerun-sdk (``pip install rerun-sdk``).

Per frame (timeline ``frame`` and ``camera_time``): the RGB image, the depth, the femur
probability of the crop, the registered model's distal surface as points in the camera frame,
the trajectory of the distal femur centre, and the fit figures as scalars. With a viewer
running (``rerun``) the data stream to it; otherwise they are saved to ``DIR/track.rrd``
(open with ``rerun DIR/track.rrd``).
"""

from __future__ import annotations

import numpy as np

from mreg.geometry import se3_np


class ViewerError(RuntimeError):
    """The viewer cannot start (rerun-sdk missing)."""


class RerunViewer:
    def __init__(self, rrd_path, model, spawn=False):
        try:
            import rerun as rr
        except ImportError as e:
            raise ViewerError("--config.output.viewer=rerun needs rerun-sdk: pip install rerun-sdk") from e
        self.rr = rr
        rr.init("mreg track", spawn=spawn)
        if not spawn:
            rr.save(str(rrd_path))
        self.model = model
        self.surface = model.distal_vertices[:: max(1, len(model.distal_vertices) // 3000)]
        self.trajectory = []

    def log(self, frame, est, record):
        rr = self.rr
        rr.set_time("frame", sequence=int(est.index))
        rr.set_time("camera_time", duration=float(est.timestamp_s))
        rr.log("camera/rgb", rr.Image(frame.rgb))
        rr.log("camera/depth", rr.DepthImage(np.where(frame.valid, frame.xyz[..., 2], 0.0), meter=1000.0))
        if est.prob is not None:
            rr.log("camera/femur_probability", rr.Image((255 * est.prob).astype(np.uint8)))
        if est.T_cam_femur is not None:
            pts = se3_np.transform_points(est.T_cam_femur, self.surface)
            rr.log("world/femur", rr.Points3D(pts, colors=(40, 220, 60) if est.accepted else (255, 170, 0), radii=0.6))
            self.trajectory.append(se3_np.transform_points(est.T_cam_femur, self.model.distal_centre))
            rr.log("world/trajectory", rr.LineStrips3D([np.asarray(self.trajectory)]))
        for key in ("rmse_mm", "fitness", "n_points"):
            if est.fit.get(key) is not None:
                rr.log(f"fit/{key}", rr.Scalars(float(est.fit[key])))
        rr.log("latency_ms", rr.Scalars(float(record["latency_ms"])))

    def close(self):
        try:
            self.rr.disconnect()
        except Exception:  # noqa: BLE001  (an older rerun without disconnect: nothing to close)
            pass
