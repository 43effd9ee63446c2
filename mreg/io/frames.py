"""Frames: what a depth camera delivers (``SensorFrame``) and frame records on disk (``.npz``).

A ``SensorFrame`` is what a live D415, a recording or the digital twin hands the tracking
pipeline: colour, the point map aligned to colour, validity, intrinsics, a timestamp and the
device. Ground truth, where a source has it (the twin), rides along separately as
``GroundTruth`` and is never read by the pipeline itself.

Frame records: the keys, dtypes and units are specified in data_specs/frame_record.md;
``SENSOR_KEYS`` and ``TRUTH_KEYS`` below are the machine-readable form of that table
(``REQUIRED`` = both, what the simulator writes and training reads).
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path
from typing import Optional

import numpy as np

LABELS = {"background": 0, "femur": 1, "tibia": 2, "patella": 3, "soft_tissue": 4, "instrument": 5}
LABEL_NAMES = {v: k for k, v in LABELS.items()}

# key -> (dtype, shape pattern; "H"/"W" are the image size)
SENSOR_KEYS = {
    "rgb": (np.uint8, ("H", "W", 3)),
    "xyz": (np.float32, ("H", "W", 3)),
    "valid": (np.bool_, ("H", "W")),
    "K": (np.float64, (3, 3)),
    "timestamp_s": (np.float64, ()),
}
TRUTH_KEYS = {
    "label": (np.uint8, ("H", "W")),
    "T_cam_femur": (np.float64, (4, 4)),
    "T_tracker_camMarker": (np.float64, (4, 4)),
    "T_tracker_femurMarker": (np.float64, (4, 4)),
}
REQUIRED = {**SENSOR_KEYS, **TRUTH_KEYS}


class FrameError(ValueError):
    """A frame record that is missing, truncated, corrupt or inconsistent."""


def validate_frame(frame, name="frame", require_truth=True):
    """Check keys, dtypes and shapes of a frame dict; raise FrameError naming the problem.

    ``require_truth=False`` accepts a sensor-only record (no ``TRUTH_KEYS``); ground-truth keys
    that are present are still checked.
    """
    need = REQUIRED if require_truth else SENSOR_KEYS
    missing = [k for k in need if k not in frame]
    if missing:
        raise FrameError(f"{name}: missing keys {missing}")
    H, W = np.shape(frame["valid"])[:2] if np.ndim(frame["valid"]) == 2 else (None, None)
    if H is None:
        raise FrameError(f"{name}: 'valid' must be HxW, got shape {np.shape(frame['valid'])}")
    for k, (dtype, pattern) in REQUIRED.items():
        if k not in frame:
            continue
        a = np.asarray(frame[k])
        want = tuple(H if d == "H" else W if d == "W" else d for d in pattern)
        if a.shape != want:
            raise FrameError(f"{name}: key {k!r} has shape {a.shape}, expected {want}")
        if a.dtype != dtype:
            raise FrameError(f"{name}: key {k!r} has dtype {a.dtype}, expected {np.dtype(dtype)}")
    if not np.all(np.isfinite(frame["xyz"])):
        raise FrameError(f"{name}: 'xyz' holds NaN or inf (invalid pixels must be 0 with valid=False)")
    return frame


def save_frame(path, frame, require_truth=True):
    """Validate and write a frame record (compressed .npz). Extra keys are kept."""
    validate_frame(frame, str(path), require_truth)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in frame.items()})
    tmp.replace(path)  # atomic: a crash never leaves a half-written record under the real name
    return path


def load_frame(path, require_truth=True):
    """Read and validate a frame record; a missing/corrupt file raises FrameError."""
    path = Path(path)
    if not path.is_file():
        raise FrameError(f"frame file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            frame = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise FrameError(f"{path}: corrupt or truncated frame record ({type(e).__name__}: {e})") from e
    return validate_frame(frame, str(path), require_truth)


# ----------------------------------------------------------------------------- sensor frames

@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruth:
    """What the digital twin knows about a frame and a camera does not (None where unknown)."""

    T_cam_femur: Optional[np.ndarray] = None  # (4, 4) float64, femur file (mm) -> camera
    label: Optional[np.ndarray] = None  # (H, W) uint8 class ids (LABELS)
    T_tracker_camMarker: Optional[np.ndarray] = None  # (4, 4) tracker readings, as measured
    T_tracker_femurMarker: Optional[np.ndarray] = None


@dataclasses.dataclass(frozen=True, eq=False)
class SensorFrame:
    """One RGB-D frame as a camera delivers it, depth aligned to colour (``rs.align`` to colour).

    rgb (H, W, 3) uint8; xyz (H, W, 3) float32 mm in the colour camera frame, exactly 0 where
    invalid; valid (H, W) bool; K (3, 3) float64 colour intrinsics (integer pixel centres);
    timestamp_s: capture time on the camera's clock; device_id: serial number or a name of the
    source ("sim:415", a file name); index: frame number in its source (gaps = dropped frames).
    """

    rgb: np.ndarray
    xyz: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    timestamp_s: float
    device_id: str = ""
    index: int = -1
    truth: Optional[GroundTruth] = None

    @property
    def shape(self):
        """(H, W)."""
        return self.valid.shape


def sensor_frame_from_depth(rgb, depth, depth_unit_mm, K, timestamp_s, device_id="", index=-1, truth=None):
    """A SensorFrame from a z16 depth image aligned to colour: z = depth * depth_unit_mm, 0 = no depth.

    The point map is the pinhole deprojection (``mreg.geometry.camera.deproject_depth``), as
    ``rs2_deproject_pixel_to_point`` gives it for the D415's undistorted streams.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise FrameError(f"depth must be an (H, W) image, got shape {depth.shape}")
    z = depth.astype(np.float32) * np.float32(depth_unit_mm)
    valid = depth > 0
    xyz = _rays(depth.shape, np.asarray(K, np.float64)) * z[..., None]  # 0 depth gives (0, 0, 0)
    return validate_sensor_frame(SensorFrame(np.asarray(rgb), xyz, valid, np.asarray(K, np.float64),
                                             float(timestamp_s), str(device_id), int(index), truth))


_RAYS = {}


def _rays(shape_hw, K):
    """Cached float32 ray directions (H, W, 3) with unit z (``mreg.geometry.camera.ray_directions``)."""
    from mreg.geometry.camera import ray_directions

    key = (tuple(shape_hw), K.tobytes())
    if key not in _RAYS:
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[key] = ray_directions(*shape_hw, K).astype(np.float32)
    return _RAYS[key]


def quantise_to_z16(frame_or_xyz, depth_unit_mm, valid=None):
    """The z16 depth image (H, W) uint16 a camera with ``depth_unit_mm`` would report for a point map."""
    if isinstance(frame_or_xyz, SensorFrame):
        xyz, valid = frame_or_xyz.xyz, frame_or_xyz.valid
    else:
        xyz = np.asarray(frame_or_xyz)
    z = np.round(xyz[..., 2] / depth_unit_mm)
    z = np.where(valid if valid is not None else z > 0, z, 0)
    return np.clip(z, 0, 65535).astype(np.uint16)


def sensor_frame_from_record(record, device_id="", index=-1):
    """A SensorFrame (with its GroundTruth where the record has one) from a frame-record dict."""
    validate_frame(record, device_id or "frame", require_truth=False)
    truth = None
    if any(k in record for k in TRUTH_KEYS):
        truth = GroundTruth(**{k: np.asarray(record[k]) for k in TRUTH_KEYS if k in record})
    return SensorFrame(rgb=np.asarray(record["rgb"]), xyz=np.asarray(record["xyz"]), valid=np.asarray(record["valid"]),
                       K=np.asarray(record["K"]), timestamp_s=float(record["timestamp_s"]), device_id=str(device_id),
                       index=int(index), truth=truth)


def validate_sensor_frame(frame, name="frame"):
    """Check a SensorFrame's dtypes and shapes (as ``validate_frame``); raise FrameError. Returns it."""
    d = {k: getattr(frame, k) for k in SENSOR_KEYS}
    d["timestamp_s"] = np.float64(d["timestamp_s"])
    validate_frame(d, name, require_truth=False)
    return frame
