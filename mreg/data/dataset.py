"""Training datasets: compact shards of labelled captures, splits, and a fast loader.

On disk (data_specs/dataset.md): ``DIR/shards/shard_NNNNN.npz``, each holding a block of
captures (fixed-size 160x160 point-map crops around the labelled femur, the full RGB
image for the localiser, labels and metadata), and ``DIR/index.json``. Augmentation is
not stored: sample ``i`` of the augmented set is (capture, hflip, vflip, rot90 k, scale)
drawn once from a seed (``augmentation_table``), and the loader applies those pure JAX
transforms on the fly, so 10,000 samples cost the disk space of 2,000 captures.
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


def augmentation_table(n_captures, n_samples, seed, scale_range=(0.9, 1.1), include_identity=True):
    """The augmented sample set: arrays (capture, hflip, vflip, rot_k, scale) of length n_samples.

    The first n_captures samples are the captures themselves (no flip/rotation,
    scale 1) when ``include_identity``; the rest draw captures uniformly with random
    flips, a rotation k in {-1, 0, 1} (the paper's +-90 deg) and a scale in scale_range.
    """
    rng = np.random.default_rng(seed)
    n_id = min(n_captures, n_samples) if include_identity else 0
    n_aug = n_samples - n_id
    cap = np.concatenate([np.arange(n_id), rng.integers(0, n_captures, n_aug)])
    hflip = np.concatenate([np.zeros(n_id, bool), rng.random(n_aug) < 0.5])
    vflip = np.concatenate([np.zeros(n_id, bool), rng.random(n_aug) < 0.5])
    rot = np.concatenate([np.zeros(n_id, np.int32), rng.integers(-1, 2, n_aug).astype(np.int32)])
    scale = np.concatenate([np.ones(n_id, np.float32), rng.uniform(*scale_range, n_aug).astype(np.float32)])
    return {"capture": cap.astype(np.int64), "hflip": hflip, "vflip": vflip, "rot_k": rot, "scale": scale}


def split_samples(table, session, camera_pose_id, fractions=(0.6, 0.2, 0.2), mode="random", seed=0):
    """Assign augmented samples to train/val/test: dict name -> sample indices.

    ``mode="random"``: the paper's split, samples shuffled then cut 6:2:2 (augmented
    copies of one capture and neighbouring views of one knee set-up land in different
    splits: optimistic). ``mode="session"``: leakage-free, each capture session (one knee
    set-up with all its camera poses and augmented copies) goes to one split.
    ``mode="camera_pose"``: groups of (session, camera pose), i.e. only augmentation leakage removed.
    """
    n = len(table["capture"])
    rng = np.random.default_rng(seed)
    f = np.asarray(fractions, np.float64)
    if f.shape != (3,) or np.any(f < 0) or abs(f.sum() - 1) > 1e-6:
        raise DatasetError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    if mode == "random":
        order = rng.permutation(n)
        cuts = np.round(np.cumsum(f)[:2] * n).astype(int)
        parts = np.split(order, cuts)
    elif mode in ("session", "camera_pose"):
        group = np.asarray(session, np.int64)[table["capture"]] * 100_000
        if mode == "camera_pose":
            group = group + np.asarray(camera_pose_id, np.int64)[table["capture"]]
        groups = rng.permutation(np.unique(group))
        cuts = np.round(np.cumsum(f)[:2] * len(groups)).astype(int)
        gsplit = np.split(groups, cuts)
        parts = [np.flatnonzero(np.isin(group, g)) for g in gsplit]
        parts = [rng.permutation(p) for p in parts]
    else:
        raise DatasetError(f"split mode must be 'random', 'session' or 'camera_pose', got {mode!r}")
    return dict(zip(("train", "val", "test"), parts))


# ----------------------------------------------------------------------------- loader


def _augment_one(xyz_q, valid, label, hflip, vflip, rot_k, scale, origin_rc, crop):
    """Fast path of the same augmentation: one gather per sample.

    Random crop, h/v flip, rotation k in {-1, 0, 1} and scale, exactly as composing
    ``mreg.data.transforms`` (a test checks they agree), but the pixel map is composed
    into source indices and the point values into one 2x2 matrix on (x, y), so a sample
    costs a single gather instead of every branch of every transform. ``xyz_q`` is the
    stored int16 (0.1 mm) crop; ``origin_rc`` (2,) int the random crop's top-left pixel.
    """
    import jax.numpy as jnp

    H, W = valid.shape
    r0, c0 = origin_rc[0], origin_rc[1]
    n = crop - 1
    i, j = jnp.meshgrid(jnp.arange(crop), jnp.arange(crop), indexing="ij")
    # undo the rotation: k=1 new (i, j) <- old (j, n - i); k=-1 new (i, j) <- old (n - j, i)
    ri = jnp.where(rot_k == 1, j, jnp.where(rot_k == -1, n - j, i))
    rj = jnp.where(rot_k == 1, n - i, jnp.where(rot_k == -1, i, j))
    ri = jnp.where(vflip, n - ri, ri)  # undo the vertical flip
    rj = jnp.where(hflip, n - rj, rj)  # undo the horizontal flip
    src = (ri + r0) * W + (rj + c0)
    p = xyz_q.reshape(-1, 3)[src].astype(jnp.float32) * jnp.float32(XYZ_UNIT_MM)
    x = jnp.where(hflip, -p[..., 0], p[..., 0])
    y = jnp.where(vflip, -p[..., 1], p[..., 1])
    x, y = jnp.where(rot_k == 1, y, jnp.where(rot_k == -1, -y, x)), jnp.where(rot_k == 1, -x, jnp.where(rot_k == -1, x, y))
    v = valid.reshape(-1)[src]
    out_xyz = jnp.stack([x, y, p[..., 2]], -1) * scale
    return {"xyz": jnp.where(v[..., None], out_xyz, 0.0), "valid": v, "label": label.reshape(-1, label.shape[-1])[src]}


_AUG_FNS = {}


def _augment_batch_fn(crop):
    import jax

    if crop not in _AUG_FNS:
        _AUG_FNS[crop] = jax.jit(jax.vmap(lambda *a: _augment_one(*a, crop=crop)))
    return _AUG_FNS[crop]


def n_batches(n_items, batch_size, drop_last=True):
    return n_items // batch_size if drop_last else -(-n_items // batch_size)


def epoch_order(sample_ids, seed, epoch):
    """The data order of an epoch: a pure function of (seed, epoch), so a resumed run sees the same."""
    return np.random.default_rng([int(seed), int(epoch)]).permutation(np.asarray(sample_ids))


def segmenter_batch(data, table, ids, seed, epoch, step, crop=128):
    """Batch of augmented segmenter samples for the given sample ids.

    Returns dict: xyz (B, crop, crop, 3) float32 mm, valid (B, crop, crop) bool,
    label (B, crop, crop) float32 femur mask (automatic labels), gt (same, the simulator's
    labels, for evaluation only).
    """
    import jax
    import jax.numpy as jnp

    cap = table["capture"][ids]
    xyz = data["xyz"][cap]  # int16, decoded inside the jitted augmentation
    label = np.stack([data["label"][cap], data["gt_label"][cap] == 1], -1).astype(np.uint8)
    H, W = data["valid"].shape[1:]
    origins = np.random.default_rng([int(seed), int(epoch), int(step), 29]).integers(0, [H - crop + 1, W - crop + 1], (len(ids), 2))
    out = _augment_batch_fn(int(crop))(jnp.asarray(xyz), jnp.asarray(data["valid"][cap]), jnp.asarray(label),
                                       jnp.asarray(table["hflip"][ids]), jnp.asarray(table["vflip"][ids]),
                                       jnp.asarray(table["rot_k"][ids]), jnp.asarray(table["scale"][ids]),
                                       jnp.asarray(origins, jnp.int32))
    lab = out["label"].astype(jnp.float32)
    return {"xyz": out["xyz"], "valid": out["valid"], "label": lab[..., 0], "gt": lab[..., 1]}


def segmenter_batches(data, table, sample_ids, batch_size, seed, epoch, crop=128, start_step=0, drop_last=True):
    """Iterate an epoch of segmenter batches (shuffled by (seed, epoch)); resumable at start_step."""
    order = epoch_order(sample_ids, seed, epoch)
    for step in range(start_step, n_batches(len(order), batch_size, drop_last)):
        yield segmenter_batch(data, table, order[step * batch_size:(step + 1) * batch_size], seed, epoch, step, crop)


LOCALISER_CROP_HW = (355, 627)  # the paper's localiser input, a crop of the 360x640 image


def localiser_batch(data, ids, seed, epoch, step, downsample=1, augment=True):
    """Batch of localiser inputs: rgb (B, 355/d, 627/d, 3) float32 in [0, 1], centre (B, 2) (row, col).

    A random 355x627 window of the full image (the target moves with it), RGB flips and
    photometric jitter (``augment``), then an optional integer downsampling for CPU
    training; the target is in the returned image's pixels.
    """
    import jax
    import jax.numpy as jnp

    from mreg.data import transforms as tf

    rng = np.random.default_rng([int(seed), int(epoch), int(step), 17])
    rgb_full = data["rgb"][ids]
    H, W = rgb_full.shape[1:3]
    h, w = LOCALISER_CROP_HW
    r0 = rng.integers(0, H - h + 1, len(ids)) if augment else np.full(len(ids), (H - h) // 2)
    c0 = rng.integers(0, W - w + 1, len(ids)) if augment else np.full(len(ids), (W - w) // 2)
    rgb = np.stack([rgb_full[i, r:r + h, c:c + w] for i, (r, c) in enumerate(zip(r0, c0))])
    centre = data["centre_rc"][ids] - np.stack([r0, c0], -1)
    if downsample > 1:
        d = int(downsample)
        rgb = rgb[:, : h // d * d, : w // d * d].reshape(len(ids), h // d, d, w // d, d, 3).mean((2, 4))
        centre = (centre - (d - 1) / 2.0) / d
    rgb = jnp.asarray(rgb, jnp.float32) / 255.0
    centre = jnp.asarray(centre, jnp.float32)
    if augment:
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(int(seed) + 1), int(epoch) * 1_000_003 + int(step)), len(ids))
        rgb, centre = jax.vmap(tf.augment_localiser)(rgb, centre, keys)
    return {"rgb": rgb, "centre": centre}
