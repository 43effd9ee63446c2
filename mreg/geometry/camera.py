"""Pinhole camera model as librealsense uses it (no distortion on D415 depth).

Pixel (u, v) = (column, row) has its centre at integer coordinates, as in
``rs2_deproject_pixel_to_point``: ``x = (u - cx) / fx * z``. The camera frame is
x right, y down, z forward (mm).
"""

from __future__ import annotations

import numpy as np


def intrinsics_matrix(fx, fy, cx, cy):
    """3x3 float64 intrinsics matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def pixel_grid(height, width, xp=np):
    """(u, v) grids of shape (H, W): column and row index of every pixel."""
    v, u = xp.meshgrid(xp.arange(height), xp.arange(width), indexing="ij")
    return u, v


def deproject_depth(depth_mm, K, xp=np):
    """Depth (H, W) in mm -> point map (H, W, 3) in mm; 0 depth stays (0, 0, 0)."""
    depth = xp.asarray(depth_mm)
    H, W = depth.shape[-2:]
    u, v = pixel_grid(H, W, xp)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return xp.stack([x, y, depth], -1)


def project(points, K, xp=np):
    """Points (..., 3) in mm in the camera frame -> pixel coordinates (..., 2) as (u, v)."""
    p = xp.asarray(points)
    z = p[..., 2]
    zs = xp.where(xp.abs(z) > 1e-9, z, 1.0)
    u = p[..., 0] / zs * K[0, 0] + K[0, 2]
    v = p[..., 1] / zs * K[1, 1] + K[1, 2]
    return xp.stack([u, v], -1)


def ray_directions(height, width, K):
    """Unit-z ray directions (H, W, 3): the point at depth z of pixel (u, v) is z * dir."""
    u, v = pixel_grid(height, width)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], -1)
    return d
