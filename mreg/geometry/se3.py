"""SE(3) and SO(3) on 4x4 homogeneous matrices, in JAX (jit- and vmap-able).

Conventions (twist ``xi = (v mm, w rad)``, updates ``T <- T @ exp(delta)``) are those of
the ``mreg.geometry`` package docstring; ``mreg.geometry.se3_np`` is the float64 NumPy twin.

All functions broadcast over leading axes: ``exp`` takes (..., 6) and returns
(..., 4, 4); ``log`` the reverse. They accept NumPy arrays too and return JAX
arrays.
"""

from __future__ import annotations

import jax.numpy as jnp

_SMALL = 1e-6
_SERIES = 0.04  # below t^2 = 0.04 (t = 0.2 rad) use Taylor series for cancelling terms


def skew(w):
    """(..., 3) -> (..., 3, 3) cross-product matrix, skew(a) @ b == a x b."""
    w = jnp.asarray(w)
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], z, -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _angle_coeffs(theta2):
    """(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) from t^2, accurate in float32.

    1 - cos t is formed as 2 sin^2(t/2); the third coefficient uses its Taylor
    series below t = 0.2, where t - sin t cancels catastrophically.
    """
    tiny = theta2 < 1e-12
    series = theta2 < _SERIES
    t2 = jnp.where(tiny, 1.0, theta2)
    t = jnp.sqrt(t2)
    a = jnp.where(tiny, 1.0 - theta2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(tiny, 0.5 - theta2 / 24.0, 2.0 * jnp.sin(0.5 * t) ** 2 / t2)
    ts = jnp.where(series, 1.0, t)
    c_series = 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0 - theta2**3 / 362880.0
    c = jnp.where(series, c_series, (ts - jnp.sin(ts)) / (ts * ts * ts))
    return a, b, c


def so3_exp(w):
    """Rotation vector (..., 3) in rad -> rotation matrix (..., 3, 3) (Rodrigues)."""
    w = jnp.asarray(w)
    theta2 = jnp.sum(w * w, -1)[..., None, None]
    a, b, _ = _angle_coeffs(theta2)
    W = skew(w)
    eye = jnp.eye(3, dtype=W.dtype)
    return eye + a * W + b * (W @ W)


def matrix_to_quaternion(R):
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) as (w, x, y, z), w >= 0.

    Shepperd's method: picks the numerically best of four branches per input.
    """
    R = jnp.asarray(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            jnp.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            jnp.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            jnp.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )  # (..., 4 branches, 4)
    diag = jnp.stack([tr, m00, m11, m22], -1)
    k = jnp.argmax(diag, -1)
    q = jnp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def so3_log(R):
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3) in rad, angle in [0, pi]."""
    q = matrix_to_quaternion(R)
    v = q[..., 1:]
    s2 = jnp.sum(v * v, -1, keepdims=True)
    small = s2 < 1e-14
    s = jnp.sqrt(jnp.where(small, 1.0, s2))  # safe: no NaN gradient at the identity
    theta = 2.0 * jnp.arctan2(s, q[..., :1])
    scale = jnp.where(small, 2.0 / jnp.maximum(q[..., :1], 1e-12), theta / s)
    return v * scale



def from_rt(R, t):
    """Rotation (..., 3, 3) and translation (..., 3) -> (..., 4, 4)."""
    R = jnp.asarray(R)
    t = jnp.asarray(t, dtype=R.dtype)
    top = jnp.concatenate([R, t[..., :, None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=R.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def exp(xi):
    """Twist (..., 6) = (v mm, w rad) -> transform (..., 4, 4)."""
    xi = jnp.asarray(xi)
    v, w = xi[..., :3], xi[..., 3:]
    theta2 = jnp.sum(w * w, -1)[..., None, None]
    a, b, c = _angle_coeffs(theta2)
    W = skew(w)
    W2 = W @ W
    eye = jnp.eye(3, dtype=W.dtype)
    R = eye + a * W + b * W2
    V = eye + b * W + c * W2
    return from_rt(R, (V @ v[..., None])[..., 0])


def log(T):
    """Transform (..., 4, 4) -> twist (..., 6) = (v mm, w rad)."""
    T = jnp.asarray(T)
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    theta2 = jnp.sum(w * w, -1)[..., None, None]
    series = theta2 < _SERIES
    t2 = jnp.where(series, 1.0, theta2)
    th = jnp.sqrt(t2)
    # V^-1 = I - W/2 + k W^2 with k = (1 - (th sin th) / (2 (1 - cos th))) / th^2
    k = jnp.where(
        series,
        1.0 / 12.0 + theta2 / 720.0 + theta2**2 / 30240.0 + theta2**3 / 1209600.0,
        (1.0 - th * jnp.sin(th) / (4.0 * jnp.sin(0.5 * th) ** 2)) / t2,
    )
    W = skew(w)
    eye = jnp.eye(3, dtype=W.dtype)
    Vinv = eye - 0.5 * W + k * (W @ W)
    return jnp.concatenate([(Vinv @ t[..., None])[..., 0], w], -1)


def inverse(T):
    """Inverse of a rigid transform (..., 4, 4), without a general matrix inverse."""
    T = jnp.asarray(T)
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    return from_rt(Rt, -(Rt @ T[..., :3, 3:])[..., 0])


def compose(T_a_b, T_b_c):
    """T_a_c = T_a_b @ T_b_c (broadcasting)."""
    return jnp.asarray(T_a_b) @ jnp.asarray(T_b_c)


def transform_points(T_a_b, p_b):
    """Map points (..., N, 3) in frame b into frame a with T_a_b (..., 4, 4)."""
    T = jnp.asarray(T_a_b)
    p = jnp.asarray(p_b)
    return p @ jnp.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]




def adjoint(T):
    """6x6 adjoint of T for the (v, w) ordering: Ad(T) @ xi == log(T exp(xi) T^-1) to first order."""
    T = jnp.asarray(T)
    R, t = T[..., :3, :3], T[..., :3, 3]
    z = jnp.zeros_like(R)
    top = jnp.concatenate([R, skew(t) @ R], -1)
    bot = jnp.concatenate([z, R], -1)
    return jnp.concatenate([top, bot], -2)
