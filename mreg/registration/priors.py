"""Prior terms of the ICP's Gauss-Newton normal equations (``icp.icp(..., prior=...)``).

A prior is a NamedTuple (a pytree: it enters the jitted solver as data) with a method
``normal_equations(A, centroid) -> (H (6, 6), g (6,), cost ())``: the Gauss-Newton Hessian
J^T L J, gradient J^T L e and cost e^T L e of its residual ``e`` with information matrix
``L``, for a right perturbation ``A @ exp(delta)`` of the solver's centred pose ``A``
(``T_model_points = A @ translation(-centroid)``, ``centroid`` the points' weighted
centroid in their own frame), ``delta = (v mm, w rad)`` in the ordering of
mreg.geometry.se3. The solver adds ``H`` and ``g`` to the data term's J^T W J and J^T W r,
whose residuals (mm) carry the input and kernel weights only; so a prior's information is
in the data term's units: for residual noise sigma_r, a prior of standard deviation sigma
has information (sigma_r / sigma)^2.

- ``HipPrior``: the femoral head centre (model frame) should map to the hip centre
  estimated in the points' frame (mreg.registration.hip finds both); e in mm.
- ``PosePrior``: a Gaussian on the pose's tangent about a reference pose,
  ``e = log(T_ref^-1 T_model_points)`` (so ``T_model_points = T_ref @ exp(e)``), (v, w).

``prior`` may also be a tuple of such terms (their sums enter), or None.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mreg.geometry import se3


def _translation(c):
    return se3.from_rt(jnp.eye(3, dtype=c.dtype), c)


class HipPrior(NamedTuple):
    """Hip-centre constraint: the femoral head centre ``head_model`` (model frame, mm) should map to
    ``centre_points`` (the hip centre in the points' frame, mm), with information matrix ``info``
    (3x3, 1/mm^2, e.g. inv(covariance of the hip-centre estimate) x weight)."""

    centre_points: jax.Array
    head_model: jax.Array
    info: jax.Array

    def normal_equations(self, A, centroid):
        """e = c - A^-1 h in the centred points' frame (c the hip centre, h the head centre)."""
        c = self.centre_points - centroid
        h = se3.transform_points(se3.inverse(A), self.head_model[None])[0]
        e = c - h
        Jh = jnp.concatenate([jnp.eye(3, dtype=A.dtype), -se3.skew(h)], -1)
        L = self.info.astype(A.dtype)
        return Jh.T @ L @ Jh, Jh.T @ (L @ e), e @ L @ e


class PosePrior(NamedTuple):
    """Gaussian prior on the pose: ``e = log(T_ref^-1 T_model_points)`` (v mm, w rad) with information
    ``info`` (6, 6) in that (v, w) order (see the module docstring for its units)."""

    T_ref: jax.Array
    info: jax.Array

    def normal_equations(self, A, centroid):
        """Exact Jacobian of e with respect to the right perturbation of A (forward-mode autodiff)."""
        Tr_inv = se3.inverse(self.T_ref.astype(A.dtype)) @ A
        back = _translation(-centroid.astype(A.dtype))
        residual = lambda delta: se3.log(Tr_inv @ se3.exp(delta) @ back)  # noqa: E731
        zero = jnp.zeros(6, A.dtype)
        e = residual(zero)
        J = jax.jacfwd(residual)(zero)
        L = self.info.astype(A.dtype)
        return J.T @ L @ J, J.T @ (L @ e), e @ L @ e


def pose_prior(T_ref, sigma_trans_mm, sigma_rot_deg, residual_sigma_mm=1.0, dtype=jnp.float32):
    """PosePrior about ``T_ref`` (4, 4) with isotropic standard deviations ``sigma_trans_mm`` (of the
    tangent's v) and ``sigma_rot_deg`` (of its w), against data residuals of scale ``residual_sigma_mm``:
    info = diag((residual_sigma / sigma_trans)^2 x 3, (residual_sigma / sigma_rot_rad)^2 x 3)."""
    info = np.diag(np.r_[np.full(3, (residual_sigma_mm / sigma_trans_mm) ** 2),
                         np.full(3, (residual_sigma_mm / np.radians(sigma_rot_deg)) ** 2)])
    return PosePrior(T_ref=jnp.asarray(T_ref, dtype), info=jnp.asarray(info, dtype))


def prior_normal_equations(prior, A, centroid):
    """Sum of the (H, g, cost) of ``prior``: None, one term, or a tuple of terms."""
    terms = () if prior is None else (prior,) if hasattr(prior, "normal_equations") else tuple(prior)
    H = jnp.zeros((6, 6), A.dtype)
    g = jnp.zeros(6, A.dtype)
    cost = jnp.zeros((), A.dtype)
    for term in terms:
        Ht, gt, ct = term.normal_equations(A, centroid)
        H, g, cost = H + Ht, g + gt, cost + ct
    return H, g, cost
