"""Overlay images of tracked frames: the segmentation and the registered model's outline on the RGB."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mreg.geometry import se3_np
from mreg.geometry.camera import project

COLOURS = {"accepted": (40, 220, 60), "coasting": (255, 170, 0), "rejected": (230, 40, 40)}  # RGB


def overlay_image(frame, est, model, max_points=4000):
    """RGB uint8 (H, W, 3): the femur probability tinted inside the crop (its box drawn), and the
    camera-facing side of the model's distal surface projected at the estimated pose (green
    accepted, orange coasting)."""
    import cv2

    img = frame.rgb.copy()
    if est.prob is not None and est.crop_origin_rc is not None:
        r0, c0 = (int(x) for x in est.crop_origin_rc)
        s = est.prob.shape[0]
        win = img[r0:r0 + s, c0:c0 + s].astype(np.float32)
        p = est.prob[..., None]
        img[r0:r0 + s, c0:c0 + s] = np.clip(win * (1 - 0.5 * p) + 0.5 * p * np.array([255.0, 230.0, 0.0]), 0, 255)
        cv2.rectangle(img, (c0, r0), (c0 + s - 1, r0 + s - 1), (255, 255, 255), 1)
    if est.T_cam_femur is not None:
        step = max(1, len(model.distal_vertices) // max_points)
        v = se3_np.transform_points(est.T_cam_femur, model.distal_vertices[::step])
        n = model.distal_normals[::step] @ est.T_cam_femur[:3, :3].T
        facing = np.sum(n * v, 1) < 0  # the side of the model that faces the camera
        uv = np.round(project(v, frame.K)).astype(int)
        H, W = frame.shape
        ok = facing & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        colour = COLOURS["accepted" if est.accepted else "coasting"]
        img[uv[ok, 1], uv[ok, 0]] = colour
    label = f"#{est.index} {est.mode} {'ok' if est.accepted else ' '.join(f.split(':')[0] for f in est.flags)}"
    cv2.putText(img, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_overlay(path, frame, est, model):
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), overlay_image(frame, est, model)[..., ::-1])
