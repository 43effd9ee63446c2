"""Where the femur lies in a view: aiming a camera so a point lands at a chosen pixel, and the
femur's image centre and share of the segmenter's crop.

Pixels follow the repository's convention: centres at integer coordinates, ``(row, col)``
pairs for image positions (``centre_rc``), ``K`` maps camera coordinates to ``(col, row, 1)``.
``femur_crop_share`` is the statistic the paper's test set gives as about 0.075: the fraction
of the ``size`` x ``size`` window around the femur's image centre (the localiser's target:
the centroid of the valid femur pixels, ``femur_centre_px``) that is femur, the window shifted
inside the image as ``mreg.data.dataset.crop_capture`` and ``mreg.inference.Segment`` cut it.
"""

from __future__ import annotations

import numpy as np

from mreg.geometry.se3_np import minimal_rotation
from mreg.io.frames import LABELS


class ViewError(ValueError):
    """Bad arguments to the view helpers (shapes, pixel outside the image, empty label)."""


def aim_target_at_pixel(T_world_cam, target_world, K, target_rc):
    """``T_world_cam`` turned about the camera centre so that ``target_world`` projects to ``target_rc``.

    The camera keeps its position; the rotation is the smallest that moves the target's line of
    sight onto the pixel's ray (so a camera looking at the target keeps nearly its roll).
    """
    T = np.asarray(T_world_cam, np.float64)
    K = np.asarray(K, np.float64)
    if T.shape != (4, 4) or K.shape != (3, 3):
        raise ViewError(f"T_world_cam must be (4, 4) and K (3, 3), got {T.shape} and {K.shape}")
    r, c = (float(x) for x in target_rc)
    ray = np.linalg.solve(K, [c, r, 1.0])
    ray = ray / np.linalg.norm(ray)
    to_target = T[:3, :3].T @ (np.asarray(target_world, np.float64) - T[:3, 3])
    n = np.linalg.norm(to_target)
    if n < 1e-9:
        raise ViewError("the target lies at the camera centre")
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ minimal_rotation(ray, to_target / n)
    return out


def sample_target_px(rng, image_size, fraction):
    """A pixel ``(row, col)`` uniform in the central ``fraction`` of the width and the height of the image."""
    W, H = (int(x) for x in image_size)
    if not 0.0 <= float(fraction) <= 1.0:
        raise ViewError(f"view fraction must lie in [0, 1], got {fraction}")
    f = float(fraction) / 2
    return np.array([(H - 1) / 2 + rng.uniform(-f, f) * H, (W - 1) / 2 + rng.uniform(-f, f) * W])


def view_kwargs(cfg, bench):
    """``motion.static_protocol``'s view arguments for a session: ``cfg.scene.view``,
    ``view_fraction`` and ``view_distance_power``, the bench's colour camera, and the offset view's pixels drawn from the
    session's own stream ``np.random.default_rng([cfg.seed, session, 184, 1])``."""
    cam = bench.cam
    return dict(view=str(cfg.scene.view), K=cam.K_colour, image_size=(cam.colour.width, cam.colour.height),
                view_fraction=float(cfg.scene.view_fraction), view_distance_power=float(cfg.scene.view_distance_power),
                view_rng=np.random.default_rng([int(cfg.seed), int(bench.session), 184, 1]))


def femur_centre_px(frame, use_valid=True):
    """``(row, col)`` float64 centroid of a frame record's femur pixels (valid ones: the localiser's target); None if none."""
    label = np.asarray(frame["label"])
    m = label == LABELS["femur"]
    if use_valid and "valid" in frame:
        m = m & np.asarray(frame["valid"], bool)
    if not m.any():
        return None
    rows, cols = np.nonzero(m)
    return np.array([rows.mean(), cols.mean()])


def femur_crop_share(label, centre_px, size=128):
    """Fraction of the ``size`` x ``size`` window around ``centre_px`` (row, col) whose label is femur.

    The window's top-left pixel is ``round(centre) - size // 2``, shifted to lie inside the image
    (as the dataset's and the segmenter's crops are cut).
    """
    label = np.asarray(label)
    if label.ndim != 2:
        raise ViewError(f"label must be (H, W), got shape {label.shape}")
    H, W = label.shape
    size = int(size)
    if H < size or W < size:
        raise ViewError(f"image {H}x{W} is smaller than the {size}x{size} crop")
    r0 = int(np.clip(np.round(centre_px[0]) - size // 2, 0, H - size))
    c0 = int(np.clip(np.round(centre_px[1]) - size // 2, 0, W - size))
    return float((label[r0:r0 + size, c0:c0 + size] == LABELS["femur"]).mean())
