"""Robust kernels as IRLS weight functions w(r) of a residual r (mm) and a scale k (mm).

The weighted Gauss-Newton step with weights w(r_i) minimises sum rho(r_i) at its fixed point:
- "l2":    rho = r^2/2,                       w = 1 (the paper's choice, the default)
- "huber": rho = r^2/2 (|r|<=k), k|r|-k^2/2,  w = min(1, k/|r|)
- "tukey": rho = k^2/6 (1-(1-(r/k)^2)^3),     w = (1-(r/k)^2)^2 for |r|<k, else 0
- "geman_mcclure": rho = (r^2/2)/(1+(r/k)^2) (up to scale), w = 1/(1+(r/k)^2)^2

Occlusion-aware scale: with ``scale_behind`` given, residuals r < 0 use it as k instead of
``scale``. The point-to-plane residual r = n . (T p - q) is negative for a point behind the
model surface when the model normals face the viewer (a depth map's, oriented to the
camera): such a point may be hidden under the surface (occluded) and is let go within
``scale_behind``, while one in front of it lies in free space and is pulled back within
``scale``.
"""

from __future__ import annotations

import jax.numpy as jnp

KERNELS = ("l2", "huber", "tukey", "geman_mcclure")


class KernelError(ValueError):
    """An unknown robust kernel name or a bad scale."""


def kernel_weight(r, kind="l2", scale=1.0, scale_behind=None):
    """IRLS weights (same shape as r) for residuals r with kernel ``kind`` and scale (mm);
    ``scale_behind`` (mm): the scale of the residuals r < 0 (occlusion-aware, see above)."""
    if kind == "l2":
        return jnp.ones_like(r)
    if scale_behind is not None:
        scale = jnp.where(r < 0, scale_behind, scale).astype(r.dtype)
    a = jnp.abs(r)
    if kind == "huber":
        return jnp.where(a <= scale, 1.0, scale / jnp.maximum(a, 1e-30)).astype(r.dtype)
    if kind == "tukey":
        u = (r / scale) ** 2
        return jnp.where(u < 1.0, (1.0 - u) ** 2, 0.0).astype(r.dtype)
    if kind == "geman_mcclure":
        return (1.0 / (1.0 + (r / scale) ** 2) ** 2).astype(r.dtype)
    raise KernelError(f"unknown robust kernel {kind!r}; known: {', '.join(KERNELS)}")


def check_kernel(kind, scale, scale_behind=None):
    """Raise KernelError for an unknown kernel or a non-positive scale."""
    if kind not in KERNELS:
        raise KernelError(f"unknown robust kernel {kind!r}; known: {', '.join(KERNELS)}")
    if kind != "l2" and not scale > 0:
        raise KernelError(f"kernel scale must be positive (mm), got {scale}")
    if kind != "l2" and scale_behind is not None and not scale_behind > 0:
        raise KernelError(f"kernel scale behind the surface must be positive (mm), got {scale_behind}")
