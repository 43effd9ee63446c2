"""Training datasets: compact shards of labelled captures, and their train/val/test split.

On disk (data_specs/dataset.md): ``DIR/shards/shard_NNNNN.npz``, each holding a block of
captures (fixed-size 160x160 point-map crops around the labelled femur, the full RGB
image for the localiser, labels and metadata), and ``DIR/index.json``. Augmentation is
not stored: training draws it afresh in every step (``mreg.train.steps``).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

XYZ_UNIT_MM = 0.1  # point-map crops are stored as int16 in 0.1 mm units (+-3.2 m range)
CROP = 160  # stored crop size (the paper's 160x160 window)

SHARD_KEYS = {
    # key: (dtype, shape after the capture axis)
    "xyz": (np.int16, (CROP, CROP, 3)),  # 0.1 mm, camera frame, 0 where invalid
    "valid": (np.bool_, (CROP, CROP)),
    "label": (np.uint8, (CROP, CROP)),  # automatic femur label (0/1)
    "gt_label": (np.uint8, (CROP, CROP)),  # the simulator's class ids (evaluation only)
    "crop_origin": (np.int32, (2,)),  # (row, col) of the crop's top-left pixel in the image
    "centre_rc": (np.float32, (2,)),  # localiser target: centre of the labelled femur pixels
    "rgb": (np.uint8, None),  # (H, W, 3) full colour image
    "K": (np.float64, (3, 3)),
    "T_cam_femur": (np.float64, (4, 4)),
    "session": (np.int32, ()),
    "camera_pose_id": (np.int32, ()),
    "auto_label_iou": (np.float32, ()),
}


class DatasetError(ValueError):
    """A dataset folder or shard that does not match the expected format."""


def crop_capture(xyz, valid, label, gt_label, centre_rc, size=CROP):
    """Fixed-size crop (NumPy) centred at (row, col), clamped inside the image.

    Returns (xyz, valid, label, gt_label, origin_rc). The window is shifted to stay
    inside the image (never padded), so every stored pixel is a real camera pixel.
    """
    H, W = valid.shape
    if H < size or W < size:
        raise DatasetError(f"image {H}x{W} is smaller than the {size}x{size} crop")
    r0 = int(np.clip(np.round(centre_rc[0]) - size // 2, 0, H - size))
    c0 = int(np.clip(np.round(centre_rc[1]) - size // 2, 0, W - size))
    s = (slice(r0, r0 + size), slice(c0, c0 + size))
    return xyz[s], valid[s], label[s], gt_label[s], np.array([r0, c0], np.int32)


def rgb_crops(rgb, crop_origin, size=CROP):
    """The colour crops registered to the stored point-map crops: (N, size, size, 3) uint8.

    ``rgb`` (N, H, W, 3) full colour images, ``crop_origin`` (N, 2) the crops' (row, col) origins
    (shard key ``crop_origin``). The point map is in the colour camera's frame, pixel for pixel.
    """
    rgb, crop_origin = np.asarray(rgb), np.asarray(crop_origin)
    H, W = rgb.shape[1:3]
    if len(rgb) != len(crop_origin):
        raise DatasetError(f"{len(rgb)} colour images but {len(crop_origin)} crop origins")
    r0, c0 = crop_origin[:, 0], crop_origin[:, 1]
    if len(rgb) and (r0.min() < 0 or c0.min() < 0 or (r0 + size).max() > H or (c0 + size).max() > W):
        raise DatasetError(f"a {size}x{size} crop origin lies outside the {H}x{W} colour image")
    return np.stack([rgb[i, r:r + size, c:c + size] for i, (r, c) in enumerate(zip(r0, c0))]) \
        if len(rgb) else np.zeros((0, size, size, 3), np.uint8)


def encode_xyz(xyz_mm, valid):
    """float mm -> int16 in XYZ_UNIT_MM units (0 where invalid)."""
    q = np.round(np.where(valid[..., None], xyz_mm, 0.0) / XYZ_UNIT_MM)
    if np.abs(q).max(initial=0) > 32767:
        raise DatasetError("point map exceeds the int16 range (|coordinate| > 3276 mm)")
    return q.astype(np.int16)


def decode_xyz(xyz_q):
    """int16 0.1 mm -> float32 mm."""
    return np.asarray(xyz_q, np.float32) * np.float32(XYZ_UNIT_MM)


def write_shard(path, records):
    """Write a list of capture dicts (keys of SHARD_KEYS) as one shard, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for k, (dtype, _) in SHARD_KEYS.items():
        arrays[k] = np.stack([np.asarray(r[k], dtype) for r in records])
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)  # uncompressed: loading speed matters more than disk
    tmp.replace(path)


def read_shard(path):
    """Read and check one shard; raises DatasetError on a corrupt or mismatched file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: corrupt or truncated shard ({type(e).__name__}: {e})") from e
    for k, (dtype, shape) in SHARD_KEYS.items():
        if k not in out:
            raise DatasetError(f"{path}: missing key {k!r}")
        if out[k].dtype != dtype or (shape is not None and out[k].shape[1:] != shape):
            raise DatasetError(f"{path}: key {k!r} is {out[k].dtype}{out[k].shape[1:]}, expected {np.dtype(dtype)}{shape}")
    return out


def load_dataset(directory):
    """Concatenate every shard of a dataset folder into one dict of arrays (captures axis 0)."""
    directory = Path(directory)
    index_path = directory / "index.json"
    if not index_path.is_file():
        raise DatasetError(f"no dataset at {directory} (index.json missing); make one with `mreg make-dataset`")
    index = json.loads(index_path.read_text())
    parts = [read_shard(directory / "shards" / name) for name in index["shards"]]
    if not parts:
        raise DatasetError(f"dataset {directory} has no shards")
    data = {k: np.concatenate([p[k] for p in parts]) for k in SHARD_KEYS}
    data["index"] = index
    return data


def split_captures(session, camera_pose_id, fractions, mode="random", seed=0):
    """Assign captures to train/val/test: dict name -> capture indices (in the split's drawn order).

    ``session``, ``camera_pose_id``: (N,) per capture. ``mode="random"``: the paper's split,
    captures shuffled then cut by ``fractions`` (neighbouring views of one knee set-up land in
    different splits: optimistic). ``mode="session"``: leakage-free, each capture session (one
    knee set-up with all its camera poses) goes to one split. ``mode="camera_pose"``: groups of
    (session, camera pose).
    """
    n = len(session)
    rng = np.random.default_rng(seed)
    f = np.asarray(fractions, np.float64)
    if f.shape != (3,) or np.any(f < 0) or abs(f.sum() - 1) > 1e-6:
        raise DatasetError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    if mode == "random":
        order = rng.permutation(n)
        cuts = np.round(np.cumsum(f)[:2] * n).astype(int)
        parts = np.split(order, cuts)
    elif mode in ("session", "camera_pose"):
        group = np.asarray(session, np.int64) * 100_000
        if mode == "camera_pose":
            group = group + np.asarray(camera_pose_id, np.int64)
        groups = rng.permutation(np.unique(group))
        cuts = np.round(np.cumsum(f)[:2] * len(groups)).astype(int)
        gsplit = np.split(groups, cuts)
        parts = [np.flatnonzero(np.isin(group, g)) for g in gsplit]
        parts = [rng.permutation(p) for p in parts]
    else:
        raise DatasetError(f"split mode must be 'random', 'session' or 'camera_pose', got {mode!r}")
    return dict(zip(("train", "val", "test"), parts))
