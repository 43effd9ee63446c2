"""SE(3), SO(3) and vectors in NumPy float64: the host-side twin of ``mreg.geometry.se3``.

The conventions (tangent ordering, transform names) are those of the ``mreg.geometry``
package docstring. This side serves the simulator and per-frame bookkeeping outside jitted
code (pose filters, the tracking state), where a 4x4 float64 product is cheaper than a device
round trip and float32 would lose the sub-micron precision of a pose 0.5 m from the camera.
``exp``/``log`` broadcast over leading axes; ``adjoint`` satisfies ``T exp(xi) T^-1 = exp(Ad(T) xi)``.
"""

from __future__ import annotations

import numpy as np


class GeometryError(ValueError):
    """Degenerate geometric input: a zero direction, parallel vectors, too few points for a fit."""



def as_pose(T, name="T", error=GeometryError):
    """``T`` as float64 (..., 4, 4) transforms; ``error(message)`` raised for another shape or a NaN / inf."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise error(f"{name} must be a 4x4 homogeneous transform (..., 4, 4), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise error(f"{name} holds NaN or inf")
    return T

def unit(v):
    """Unit vectors along v (..., 3) float64; a zero vector stays zero."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def orthogonalise(v, axis):
    """Unit component (3,) of v (3,) perpendicular to the unit vector axis (3,)."""
    return unit(v - np.dot(v, axis) * axis)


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
    b = np.where(small, 0.5 - theta2 / 24.0, 2.0 * np.sin(0.5 * t) ** 2 / t2)
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (t - np.sin(t)) / (t2 * t))
    return a, b, c


def so3_exp(w):
    """Rotation vectors (..., 3) rad -> rotation matrices (..., 3, 3) (Rodrigues, series below 1e-8 rad)."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    K = skew(w)
    return np.eye(3) + a * K + b * (K @ K)


def axis_angle(axis, angle_rad):
    """Rotation matrix (3, 3) of a right-handed turn by angle_rad about axis (3,), normalised here."""
    return so3_exp(unit(axis) * angle_rad)


def minimal_rotation(a, b):
    """Rotation (3, 3) taking the direction of a (3,) onto that of b (3,) by the smallest angle."""
    a, b = unit(a), unit(b)
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    if s < 1e-12:
        return np.eye(3)
    return so3_exp(c / s * np.arctan2(s, a @ b))


def from_rt(R, t):
    """Rotations (..., 3, 3) and translations (..., 3) -> transforms (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def rotation_about_line(point, axis, angle_rad):
    """Transform (4, 4) turning by angle_rad about the line through point (3,) along axis (3,)."""
    R = axis_angle(axis, angle_rad)
    point = np.asarray(point, dtype=np.float64)
    return translation(point) @ from_rt(R, np.zeros(3)) @ translation(-point)


def look_at(eye, target, image_up, roll_rad=0.0):
    """``T_world_cam`` (4, 4) of a camera at ``eye`` looking at ``target`` (world, mm).

    The camera frame is x right, y down, z forward (librealsense). ``image_up`` is the world
    direction shown towards the top of the image (its part across the line of sight);
    ``roll_rad`` then turns the camera about its optical axis (positive: about +z_cam).
    Raises GeometryError when eye and target coincide or image_up lies along the line of sight.
    """
    eye, target, up = (np.asarray(a, np.float64).reshape(3) for a in (eye, target, image_up))
    z = target - eye
    if not np.linalg.norm(z) > 1e-9:
        raise GeometryError("look_at: eye and target coincide")
    z = z / np.linalg.norm(z)
    if not np.linalg.norm(up) > 1e-12:
        raise GeometryError("look_at: image_up is zero")
    x = np.cross(z, up / np.linalg.norm(up))
    if np.linalg.norm(x) < 1e-9:
        raise GeometryError("look_at: image_up is parallel to the viewing direction")
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    R = np.stack([x, y, z], 1) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, eye
    return T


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
                 (1.0 - th * np.sin(th) / (4.0 * np.sin(0.5 * th) ** 2)) / t2)[..., None, None]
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


def interpolate(T0, T1, alpha):
    """Geodesic interpolation ``T0 exp(alpha log(T0^-1 T1))`` of transforms (..., 4, 4), alpha (...,) in [0, 1].

    A point that T0 and T1 map to the same place (e.g. a pivot) stays fixed along the way.
    """
    alpha = np.asarray(alpha, dtype=np.float64)[..., None]
    T0 = np.asarray(T0, dtype=np.float64)
    return T0 @ exp(alpha * log(inverse(T0) @ np.asarray(T1, dtype=np.float64)))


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
    """Points p_b (..., 3) in frame b -> frame a; a stack T_a_b (K, 4, 4) maps point sets (K, N, 3)."""
    T = np.asarray(T_a_b, np.float64)
    t = T[..., :3, 3] if T.ndim == 2 else T[..., None, :3, 3]
    return np.asarray(p_b, np.float64) @ np.swapaxes(T[..., :3, :3], -1, -2) + t


def rotation_angle_deg(R):
    """Angle (deg) of rotations (..., 3, 3), from the trace and the antisymmetric part (robust near 0 and pi)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(axis, axis=-1), 0.5 * (tr - 1.0)))


def project_to_so3(M):
    """The rotation nearest (Frobenius) to a 3x3 matrix, e.g. a mean of rotations (chordal mean)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
