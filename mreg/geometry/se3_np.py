"""SE(3) in NumPy float64: the host-side twin of ``mreg.geometry.se3`` (same conventions).

For per-frame bookkeeping outside jitted code (pose filters, the tracking state), where a
4x4 float64 product is cheaper than a device round trip and float32 would lose the sub-micron
precision of a pose 0.5 m from the camera. Twists are ``xi = (v mm, w rad)``; ``exp``/``log``
broadcast over leading axes; ``adjoint`` satisfies ``T exp(xi) T^-1 = exp(Ad(T) xi)``.
"""

from __future__ import annotations

import numpy as np


def skew(w):
    """(..., 3) -> (..., 3, 3), skew(a) @ b == a x b."""
    w = np.asarray(w, np.float64)
    z = np.zeros_like(w[..., 0])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _coeffs(theta2):
    """sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3, with series below t = 1e-3."""
    small = theta2 < 1e-6
    t2 = np.where(small, 1.0, theta2)
    t = np.sqrt(t2)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(t)) / t2)
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (t - np.sin(t)) / (t2 * t))
    return a, b, c


def exp(xi):
    """Twist (..., 6) -> transform (..., 4, 4)."""
    xi = np.asarray(xi, np.float64)
    v, w = xi[..., :3], xi[..., 3:]
    a, b, c = (x[..., None, None] for x in _coeffs(np.sum(w * w, -1)))
    W = skew(w)
    W2 = W @ W
    eye = np.eye(3)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = eye + a * W + b * W2
    T[..., :3, 3] = ((eye + b * W + c * W2) @ v[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def so3_log(R):
    """Rotation (..., 3, 3) -> rotation vector (..., 3), accurate near 0 and pi."""
    R = np.asarray(R, np.float64)
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    sin = 0.5 * np.linalg.norm(axis, axis=-1)
    theta = np.arctan2(sin, cos)
    scale = np.where(sin > 1e-9, theta / np.maximum(2.0 * sin, 1e-300), 0.5 + theta ** 2 / 12.0)
    w = axis * scale[..., None]
    near_pi = cos < -0.999  # the antisymmetric part vanishes: take the axis from R + I
    if np.any(near_pi):
        B = (R + np.eye(3)) / 2.0
        cols = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), -1)
        u = np.take_along_axis(B, cols[..., None, None].repeat(3, -2), -1)[..., 0]
        u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
        u = np.where((np.sum(u * axis, -1) < 0)[..., None], -u, u)
        w = np.where(near_pi[..., None], u * theta[..., None], w)
    return w


def log(T):
    """Transform (..., 4, 4) -> twist (..., 6)."""
    T = np.asarray(T, np.float64)
    w = so3_log(T[..., :3, :3])
    theta2 = np.sum(w * w, -1)
    small = theta2 < 1e-6
    t2 = np.where(small, 1.0, theta2)
    th = np.sqrt(t2)
    k = np.where(small, 1.0 / 12.0 + theta2 / 720.0,
                 (1.0 - th * np.sin(th) / (2.0 * (1.0 - np.cos(th)))) / t2)[..., None, None]
    W = skew(w)
    Vinv = np.eye(3) - 0.5 * W + k * (W @ W)
    return np.concatenate([(Vinv @ T[..., :3, 3, None])[..., 0], w], -1)


def inverse(T):
    """Inverse of rigid transforms (..., 4, 4)."""
    T = np.asarray(T, np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def translation(t):
    """Pure translations (..., 4, 4)."""
    t = np.asarray(t, np.float64)
    T = np.zeros(t.shape[:-1] + (4, 4))
    T[..., :3, :3] = np.eye(3)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def adjoint(T):
    """6x6 adjoint (v, w ordering): [[R, [t]x R], [0, R]]."""
    T = np.asarray(T, np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., :3, 3:] = skew(t) @ R
    A[..., 3:, 3:] = R
    return A


def transform_points(T_a_b, p_b):
    """Points (..., 3) in frame b -> frame a."""
    T = np.asarray(T_a_b, np.float64)
    return np.asarray(p_b, np.float64) @ T[..., :3, :3].T + T[..., :3, 3]


def rotation_angle_deg(R):
    """Angle of rotations (..., 3, 3) in degrees."""
    return np.degrees(np.linalg.norm(so3_log(R), axis=-1))


def project_to_so3(M):
    """The rotation nearest (Frobenius) to a 3x3 matrix, e.g. a mean of rotations (chordal mean)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
