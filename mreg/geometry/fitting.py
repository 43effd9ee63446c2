"""Least-squares shape fits in NumPy float64."""

from __future__ import annotations

import numpy as np

from mreg.geometry.se3_np import GeometryError


def fit_sphere(points, geometric_steps=0):
    """Least-squares sphere through points (N, 3): (centre (3,), radius, rms residual), all mm.

    The algebraic fit ``|p|^2 = 2 c.p + d`` (linear), then ``geometric_steps`` Gauss-Newton
    steps on the geometric distance ``|p - c| - r``. Raises GeometryError for fewer than 4
    points or when the algebraic fit gives no real sphere.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        raise GeometryError(f"a sphere fit needs at least 4 points, got {len(p)}")
    A = np.concatenate([2.0 * p, np.ones((len(p), 1))], 1)
    sol, *_ = np.linalg.lstsq(A, np.sum(p * p, 1), rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not r2 > 0:
        raise GeometryError("sphere fit failed: the points do not lie on a sphere")
    r = np.sqrt(r2)
    for _ in range(geometric_steps):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        u = d / np.maximum(dist, 1e-12)[:, None]
        J = np.concatenate([-u, -np.ones((len(p), 1))], 1)
        step, *_ = np.linalg.lstsq(J, -(dist - r), rcond=None)
        c, r = c + step[:3], r + step[3]
    rms = float(np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - r) ** 2)))
    return c, float(r), rms
