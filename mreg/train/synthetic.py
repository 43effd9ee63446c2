"""Small synthetic training sets (NumPy, seeded) for tests, smoke runs and timing.

They have the dtypes and shapes of the real dataset (``mreg.data.dataset``) so every code path
of the training machinery runs on them; they are not the simulator's data.

- ``segmenter_arrays``: camera-frame point maps (int16, 0.1 mm) of a smooth tilted surface
  about 350 mm away with a dome ("femur", labelled 1, 14-24 mm high) and a flatter wide bump
  (a "soft tissue" distractor, labelled 0), a few invalid holes.
- ``localiser_arrays``: smooth coloured noise images with a bright whitish disc (the target,
  ``centre_rc`` its centre) and a dimmer reddish distractor disc.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

FOCAL_PX = 600.0


def _smooth(rng, shape, sigma, amp):
    n = gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return amp * n / (n.std() + 1e-9)


def _dome(rr, cc, r0, c0, a, b, height):
    d2 = ((rr - r0) / a) ** 2 + ((cc - c0) / b) ** 2
    return height * np.sqrt(np.clip(1.0 - d2, 0.0, None)), d2 < 1.0


def segmenter_arrays(n, size=160, seed=0):
    """dict xyz int16 (n, size, size, 3) [0.1 mm], valid bool, label uint8 (0/1), rgb uint8 (n, size, size, 3)."""
    rng = np.random.default_rng(seed)
    rr, cc = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64), indexing="ij")
    xyz = np.zeros((n, size, size, 3), np.int16)
    valid = np.zeros((n, size, size), bool)
    label = np.zeros((n, size, size), np.uint8)
    for i in range(n):
        z = 350.0 + rng.uniform(-30, 30) + rng.uniform(-0.2, 0.2) * (rr - size / 2) \
            + rng.uniform(-0.2, 0.2) * (cc - size / 2) + _smooth(rng, (size, size), 12, 2.0)
        r0, c0 = rng.uniform(0.3, 0.7, 2) * size
        a, b = rng.uniform(0.15, 0.25, 2) * size
        h, fem = _dome(rr, cc, r0, c0, a, b, rng.uniform(14, 24))
        r1, c1 = rng.uniform(0.1, 0.9, 2) * size
        h2, _ = _dome(rr, cc, r1, c1, a * 1.6, b * 1.6, rng.uniform(3, 6))
        z = z - np.maximum(h, h2) + 0.3 * rng.standard_normal((size, size))
        cx = size / 2 + rng.uniform(-200, 200)
        cy = size / 2 + rng.uniform(-150, 150)
        pts = np.stack([(cc - cx) / FOCAL_PX * z, (rr - cy) / FOCAL_PX * z, z], -1)
        v = _smooth(rng, (size, size), 3, 1.0) < 1.8  # a few percent of holes
        xyz[i] = np.round(np.where(v[..., None], pts, 0.0) / 0.1).astype(np.int16)
        valid[i] = v
        label[i] = (fem & (h > np.maximum(h2, 1e-9))).astype(np.uint8)
    # a colour crop: bone-white dome on reddish tissue, with shading noise (own generator, so the
    # point maps above stay as they were)
    crng = np.random.default_rng([int(seed), 7])
    tissue, bone = np.array([150.0, 60.0, 55.0]), np.array([215.0, 195.0, 170.0])
    mix = np.clip(label.astype(np.float64) * crng.uniform(0.6, 1.0, (n, 1, 1)), 0, 1)[..., None]
    rgb = tissue + (bone - tissue) * mix + 12.0 * crng.standard_normal((n, size, size, 3))
    return {"xyz": xyz, "valid": valid, "label": label, "rgb": np.clip(rgb, 0, 255).astype(np.uint8)}


def localiser_arrays(n, hw=(96, 160), seed=0):
    """dict rgb uint8 (n, H, W, 3) and centre_rc float32 (n, 2) of the bright disc."""
    rng = np.random.default_rng(seed)
    H, W = hw
    rr, cc = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    rgb = np.zeros((n, H, W, 3), np.uint8)
    centre = np.zeros((n, 2), np.float32)
    for i in range(n):
        img = 0.35 + np.stack([_smooth(rng, (H, W), 6, 0.08) for _ in range(3)], -1)
        img *= np.array([1.0, 0.7, 0.6])  # reddish tissue
        rad = rng.uniform(0.08, 0.14) * min(H, W)
        r0 = rng.uniform(rad, H - 1 - rad)
        c0 = rng.uniform(rad, W - 1 - rad)
        r1, c1 = rng.uniform(0, H), rng.uniform(0, W)
        d1 = ((rr - r1) ** 2 + (cc - c1) ** 2) < (rad * 1.2) ** 2
        img[d1] = [0.6, 0.3, 0.3]
        d0 = ((rr - r0) ** 2 + (cc - c0) ** 2) < rad ** 2
        img[d0] = np.array([0.85, 0.82, 0.75]) + 0.03 * rng.standard_normal((d0.sum(), 3))
        rgb[i] = np.clip(img * 255, 0, 255).astype(np.uint8)
        centre[i] = np.argwhere(d0).mean(0)
    return {"rgb": rgb, "centre_rc": centre}


def split(arrays, fractions=(0.6, 0.2, 0.2)):
    """{'train','val','test'} views of an arrays dict, cut in order (the data are i.i.d.)."""
    n = len(next(iter(arrays.values())))
    a = int(round(fractions[0] * n))
    b = a + int(round(fractions[1] * n))
    return {name: {k: v[s] for k, v in arrays.items()}
            for name, s in (("train", slice(0, a)), ("val", slice(a, b)), ("test", slice(b, n)))}
