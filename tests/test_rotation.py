"""Quaternion maths: closed-form cases, scipy parity, round trips, singular-point gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from scipy.spatial.transform import Rotation

from tests.action_fixtures import SETTINGS, rotation_vectors, unit_quaternions
from vla_jax.actions.rotation import (
    quat_angle_between,
    quat_conjugate,
    quat_mul,
    quat_normalize,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
)

C45 = np.cos(np.pi / 4)
Z90 = np.array([C45, 0.0, 0.0, C45], np.float32)
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
Z180 = np.array([0.0, 0.0, 0.0, 1.0], np.float32)


def to_scipy(q):
    """Our (w, x, y, z) -> scipy's (x, y, z, w)."""
    return Rotation.from_quat(np.asarray(q, np.float64)[..., [1, 2, 3, 0]])


def assert_same_rotation(a, b, atol=1e-5):
    a, b = np.asarray(a), np.asarray(b)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a, sign * b, atol=atol)


def test_ninety_degrees_about_z():
    np.testing.assert_allclose(rotvec_to_quat(jnp.array([0.0, 0.0, np.pi / 2])), Z90, atol=1e-7)
    np.testing.assert_allclose(quat_to_rotvec(Z90), [0.0, 0.0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(Z90), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(Z90) @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-6)


def test_two_ninety_degree_turns_make_one_hundred_eighty():
    half_turn = quat_mul(Z90, Z90)
    np.testing.assert_allclose(half_turn, Z180, atol=1e-6)
    np.testing.assert_allclose(quat_to_rotvec(half_turn), [0.0, 0.0, np.pi], atol=1e-6)
    np.testing.assert_allclose(quat_angle_between(IDENTITY, half_turn), np.pi, atol=1e-6)
    np.testing.assert_allclose(quat_angle_between(Z90, half_turn), np.pi / 2, atol=1e-6)


def test_hamilton_units_and_conjugate():
    i, j, k = np.eye(4, dtype=np.float32)[1:]
    np.testing.assert_allclose(quat_mul(i, j), k)  # ij = k
    np.testing.assert_allclose(quat_mul(j, i), -k)  # ji = -k
    np.testing.assert_allclose(quat_mul(i, i), -IDENTITY)  # i^2 = -1
    np.testing.assert_allclose(quat_mul(Z90, quat_conjugate(Z90)), IDENTITY, atol=1e-7)


def test_normalize_scales_and_maps_zero_to_identity():
    np.testing.assert_allclose(quat_normalize(jnp.array([0.0, 0.0, 3.0, 4.0])), [0, 0, 0.6, 0.8], atol=1e-7)
    np.testing.assert_array_equal(quat_normalize(jnp.zeros(4)), IDENTITY)


@settings(**SETTINGS)
@given(unit_quaternions(), unit_quaternions())
def test_products_matrices_and_angles_match_scipy(a, b):
    assert_same_rotation(quat_mul(a, b), (to_scipy(a) * to_scipy(b)).as_quat()[..., [3, 0, 1, 2]])
    np.testing.assert_allclose(quat_to_matrix(a), to_scipy(a).as_matrix(), atol=1e-5)
    np.testing.assert_allclose(
        quat_angle_between(a, b), (to_scipy(a).inv() * to_scipy(b)).magnitude(), atol=2e-5
    )


@settings(**SETTINGS)
@given(unit_quaternions())
def test_log_map_matches_scipy_and_inverts(q):
    rotvec = np.asarray(quat_to_rotvec(q))
    angle = np.linalg.norm(rotvec, axis=-1)
    assert np.all(angle <= np.pi + 1e-6)
    # scipy's rotation vector is the same except possibly at exactly pi, where +-axis coincide.
    np.testing.assert_allclose(to_scipy(q).magnitude(), angle, atol=2e-5)
    assert_same_rotation(Rotation.from_rotvec(rotvec).as_quat()[..., [3, 0, 1, 2]], q)
    assert_same_rotation(rotvec_to_quat(rotvec), q)


@settings(**SETTINGS)
@given(unit_quaternions())
def test_q_and_minus_q_give_the_same_rotation_vector(q):
    np.testing.assert_array_equal(quat_to_rotvec(q), quat_to_rotvec(-q))


@settings(**SETTINGS)
@given(rotation_vectors())
def test_exp_map_matches_scipy_and_inverts(rotvec):
    q = np.asarray(rotvec_to_quat(rotvec))
    np.testing.assert_allclose(q, Rotation.from_rotvec(rotvec).as_quat()[..., [3, 0, 1, 2]], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(quat_to_rotvec(q), rotvec, atol=2e-5)


def test_tiny_rotations_are_accurate_on_both_sides_of_the_taylor_switch():
    for angle in [0.0, 1e-7, 1e-4, 9e-4, 1.1e-3, 1e-2]:
        rotvec = jnp.array([angle, -0.5 * angle, 0.25 * angle])
        expected = Rotation.from_rotvec(np.asarray(rotvec, np.float64)).as_quat()[[3, 0, 1, 2]]
        np.testing.assert_allclose(rotvec_to_quat(rotvec), expected, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(quat_to_rotvec(rotvec_to_quat(rotvec)), rotvec, rtol=1e-5, atol=1e-10)


def _finite_jacobians(fn, points):
    """Values and Jacobians of `fn` at each of `points` (one jitted, vmapped call), asserted finite."""
    points = jnp.asarray(np.stack(points), jnp.float32)
    values, jacobians = jax.jit(jax.vmap(lambda x: (fn(x), jax.jacobian(fn)(x))))(points)
    assert np.all(np.isfinite(np.asarray(values)))
    assert np.all(np.isfinite(np.asarray(jacobians))), jacobians
    return np.asarray(jacobians)


def test_gradients_at_singular_points():
    # Closed form: d exp(v)/dv at v = 0 is [0; I/2], d log(q)/dv at the identity is 2 I.
    exp_jacobians = _finite_jacobians(rotvec_to_quat, [np.zeros(3), [0.0, 0.0, np.pi], [1e-4, 0.0, 0.0]])
    np.testing.assert_allclose(exp_jacobians[0], np.vstack([np.zeros((1, 3)), 0.5 * np.eye(3)]), atol=1e-7)
    log_jacobians = _finite_jacobians(quat_to_rotvec, [IDENTITY, -IDENTITY, Z180, -Z180, Z90])
    np.testing.assert_allclose(log_jacobians[0][:, 1:], 2 * np.eye(3), atol=1e-6)
    _finite_jacobians(quat_normalize, [np.zeros(4), IDENTITY])
    _finite_jacobians(quat_to_matrix, [IDENTITY, Z180])
    pairs = [np.concatenate([s * b, b]) for b in (IDENTITY, Z90, Z180) for s in (1.0, -1.0)]
    _finite_jacobians(lambda ab: quat_angle_between(ab[:4], ab[4:]), pairs)


@pytest.mark.parametrize(
    "fn, dim",
    [(quat_to_rotvec, 4), (rotvec_to_quat, 3), (quat_to_matrix, 4), (quat_normalize, 4), (quat_conjugate, 4)],
)
def test_unary_functions_jit_vmap_and_broadcast(fn, dim):
    x = np.random.default_rng(0).normal(size=(2, 5, dim)).astype(np.float32)
    single = jax.jit(fn)
    expected = np.stack([np.stack([np.asarray(single(x[i, j])) for j in range(5)]) for i in range(2)])
    np.testing.assert_allclose(jax.jit(fn)(x), expected, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(jax.vmap(fn))(x), expected, atol=1e-6)


@pytest.mark.parametrize("fn", [quat_mul, quat_angle_between])
def test_binary_functions_jit_vmap_and_broadcast(fn):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 4)).astype(np.float32)
    b = rng.normal(size=(4,)).astype(np.float32)
    single = jax.jit(fn)
    expected = np.stack([np.asarray(single(a[i], b)) for i in range(3)])
    np.testing.assert_allclose(jax.jit(fn)(a, b), expected, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(fn, in_axes=(0, None))(a, b), expected, atol=1e-6)
