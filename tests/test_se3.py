import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mreg.geometry import se3, se3_np


def _random_twists(n, rng, max_angle=3.0):
    xi = rng.normal(size=(n, 6)) * np.array([50, 50, 50, 1, 1, 1])
    w = xi[:, 3:]
    xi[:, 3:] = w / np.linalg.norm(w, axis=1, keepdims=True) * rng.uniform(0, max_angle, (n, 1))
    return xi


@pytest.mark.slow
def test_exp_log_round_trip():
    # float32: away from pi the round trip is exact to ~1e-4 of the twist's size
    xi = _random_twists(500, np.random.default_rng(0), max_angle=2.8)
    np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=2e-3)


def test_exp_matches_matrix_exponential():
    from scipy.linalg import expm

    xi = _random_twists(20, np.random.default_rng(1))
    for x in xi:
        A = np.zeros((4, 4))
        A[:3, :3] = np.asarray(se3.skew(x[3:]))
        A[:3, 3] = x[:3]
        np.testing.assert_allclose(se3.exp(x), expm(A), atol=1e-4)


def test_rotation_is_orthonormal_and_small_angles_are_exact():
    R = se3.so3_exp(np.array([1e-9, -2e-9, 0.0]))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(np.array([1e-5, 2e-5, -1e-5]))), [1e-5, 2e-5, -1e-5], atol=1e-9)


def test_log_near_pi():
    w = np.array([0.0, 0.0, np.pi - 1e-4])
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(w)), w, atol=1e-3)


def test_inverse_compose_transform_points():
    rng = np.random.default_rng(2)
    T_a_b = se3.exp(_random_twists(1, rng)[0])
    T_b_c = se3.exp(_random_twists(1, rng)[0])
    p_c = rng.normal(size=(10, 3)) * 100
    p_a = se3.transform_points(se3.compose(T_a_b, T_b_c), p_c)
    p_a2 = se3.transform_points(T_a_b, se3.transform_points(T_b_c, p_c))
    np.testing.assert_allclose(p_a, p_a2, atol=1e-3)
    np.testing.assert_allclose(se3.inverse(T_a_b) @ T_a_b, np.eye(4), atol=1e-5)


def test_interpolate_endpoints_and_midpoint():
    rng = np.random.default_rng(3)
    T0, T1 = se3_np.exp(_random_twists(2, rng, max_angle=1.0))
    np.testing.assert_allclose(se3_np.interpolate(T0, T1, 0.0), T0, atol=1e-12)
    np.testing.assert_allclose(se3_np.interpolate(T0, T1, 1.0), T1, atol=1e-10)
    mid = se3_np.interpolate(T0, T1, 0.5)
    # the midpoint is half way along the geodesic: the two halves are equal twists
    a = se3_np.log(se3_np.inverse(T0) @ mid)
    b = se3_np.log(se3_np.inverse(mid) @ T1)
    np.testing.assert_allclose(a, b, atol=1e-10)


def test_adjoint_identity():
    rng = np.random.default_rng(4)
    T = se3.exp(_random_twists(1, rng)[0])
    xi = _random_twists(1, rng, max_angle=0.5)[0]
    lhs = T @ se3.exp(xi) @ se3.inverse(T)
    rhs = se3.exp(se3.adjoint(T) @ xi)
    np.testing.assert_allclose(lhs, rhs, atol=1e-3)


@pytest.mark.slow
def test_jit_vmap_grad():
    xi = jnp.asarray(_random_twists(8, np.random.default_rng(5)), dtype=jnp.float32)
    np.testing.assert_allclose(jax.jit(jax.vmap(se3.exp))(xi), se3.exp(xi), rtol=1e-5, atol=1e-4)
    g = jax.grad(lambda x: se3.log(se3.exp(x)).sum())(jnp.zeros(6))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, np.ones(6), atol=1e-5)
