"""Frame sources: a live camera, a recording or a folder of frame records, behind one interface.

A source yields ``SensorFrame``s (``mreg.io.frames``) in capture order:

    with open_source("runs/sim/frames") as src:      # or "realsense", "realsense:SERIAL", "x.db3"
        for frame in src.frames():
            ...

``frames()`` -> iterator of SensorFrame. ``frame.index`` is the frame number in the source;
a gap in the indices is a dropped frame (the pipeline flags it).
``info`` -> dict: ``kind`` ("realsense" | "recording" | "frames"), ``device_id``, ``width``,
``height``, ``fps``, ``depth_unit_mm``, ``path`` (None where it does not apply).
``stats`` -> dict of counters: ``delivered`` and ``skipped_corrupt`` for every source, more
where a source has them.
``close()`` releases the device or file; a source is a context manager that closes on exit.

Errors: a frame that cannot be read in the middle of a stream is skipped (its index is then
missing) and counted in ``stats["skipped_corrupt"]``; a condition that ends the stream (camera
unplugged, recording truncated or corrupt so playback cannot go on, path missing or foreign)
raises ``SourceError`` once every good frame before it has been delivered.

Sources that need librealsense live in ``mreg.io.realsense`` and import it only when built;
``open_source`` (there, beside them) opens any of the three from its spec.
"""

from __future__ import annotations

import re
from pathlib import Path

from mreg.io.frames import FrameError, load_frame, sensor_frame_from_record

class SourceError(RuntimeError):
    """A source that cannot deliver: camera missing or unplugged, recording missing, foreign or cut."""


class FrameSource:
    """Base of every source: ``frames()``, ``info``, ``stats``, ``close()`` and ``with`` support."""

    info: dict
    stats: dict

    def frames(self):
        raise NotImplementedError

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __iter__(self):
        return self.frames()


def record_index(path, position):
    """The frame number in a record's file name (the last run of digits), else its position."""
    digits = re.findall(r"\d+", Path(path).stem)
    return int(digits[-1]) if digits else position


class FrameDirSource(FrameSource):
    """Frame records (``DIR/frames/*.npz``, else ``DIR/*.npz``) in name order, with their GroundTruth.

    ``index`` is the number in the file name (``000123.npz`` -> 123). A record that cannot be
    read (truncated, corrupt, wrong keys) is skipped and counted; ``info["fps"]`` is estimated
    from the first two readable records' timestamps (None if they do not differ).
    """

    def __init__(self, directory):
        directory = Path(directory)
        if not directory.is_dir():
            raise SourceError(f"frame directory not found: {directory}")
        sub = directory / "frames"
        paths = sorted(sub.glob("*.npz")) if sub.is_dir() else []
        paths = paths or sorted(directory.glob("*.npz"))
        paths = [p for p in paths if not p.name.endswith(".tmp.npz")]  # save_frame's half-written temporaries
        if not paths:
            raise SourceError(f"no frame records (*.npz) in {directory} or {sub}")
        self.paths = paths
        self.device_id = f"frames:{directory.resolve().name}"
        self.stats = {"delivered": 0, "skipped_corrupt": 0, "skipped": []}
        first = [r for r in (self._read(p) for p in paths[:2]) if r is not None]
        if not first:
            raise SourceError(f"the first frame records in {directory} cannot be read: {paths[0]}")
        H, W = first[0]["valid"].shape
        dt = float(first[1]["timestamp_s"] - first[0]["timestamp_s"]) if len(first) == 2 else 0.0
        unit = first[0].get("depth_unit_mm")
        self.info = {"kind": "frames", "device_id": self.device_id, "width": W, "height": H,
                     "fps": 1.0 / dt if dt > 0 else None,
                     "depth_unit_mm": float(unit) if unit is not None else None,
                     "path": str(directory), "n_records": len(paths)}

    @staticmethod
    def _read(path):
        try:
            return load_frame(path, require_truth=False)
        except FrameError:
            return None

    def frames(self):
        for position, path in enumerate(self.paths):
            try:
                record = load_frame(path, require_truth=False)
            except FrameError as e:
                self.stats["skipped_corrupt"] += 1
                self.stats["skipped"].append(f"{path.name}: {e}")
                continue
            self.stats["delivered"] += 1
            yield sensor_frame_from_record(record, self.device_id, record_index(path, position))
