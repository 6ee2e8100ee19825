"""Action codec: position/rotation deltas, hand-joint PCA and ActionCodec round trips."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tests.action_fixtures import SETTINGS, STATS, jit_decode, jit_encode, random_raw, raw_vectors, rotation_vectors, unit_quaternions
from vla_jax.actions.codec import (
    PCA,
    ActionCodec,
    compact_actions,
    decode_position,
    decode_rotation,
    encode_position,
    encode_rotation,
    fit_pca,
    pca_decode,
    pca_encode,
    raw_from_compact,
)
from vla_jax.actions.normalize import unnormalize
from vla_jax.actions.rotation import quat_mul

C45 = np.cos(np.pi / 4)
X90 = np.array([C45, C45, 0.0, 0.0], np.float32)
Z90 = np.array([C45, 0.0, 0.0, C45], np.float32)


def assert_same_rotation(a, b, atol=1e-5):
    a, b = np.asarray(a), np.asarray(b)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a, sign * b, atol=atol)


def test_position_delta_closed_form():
    current, target = jnp.array([1.0, 2.0, 3.0]), jnp.array([1.5, 1.0, 3.25])
    np.testing.assert_allclose(encode_position(target, current), [0.5, -1.0, 0.25])
    np.testing.assert_allclose(decode_position(jnp.array([0.5, -1.0, 0.25]), current), target)


def test_rotation_delta_is_composed_on_the_right():
    # current = 90 deg about x; target = current * (90 deg about z): the delta is z in the body frame.
    target = quat_mul(X90, Z90)
    np.testing.assert_allclose(encode_rotation(target, X90), [0.0, 0.0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(decode_rotation(jnp.array([0.0, 0.0, np.pi / 2]), X90), target, atol=1e-6)
    # Two 90-degree turns about z: a 180-degree delta.
    np.testing.assert_allclose(encode_rotation(quat_mul(Z90, Z90), np.array([1.0, 0, 0, 0])), [0, 0, np.pi], atol=1e-6)


@settings(**SETTINGS)
@given(unit_quaternions(), unit_quaternions())
def test_rotation_round_trip_and_scipy_parity(target, current):
    rotvec = np.asarray(encode_rotation(target, current))
    reference = Rotation.from_quat(current[:, [1, 2, 3, 0]]).inv() * Rotation.from_quat(target[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(np.linalg.norm(rotvec, axis=-1), reference.magnitude(), atol=3e-5)
    decoded = np.asarray(decode_rotation(rotvec, current))
    assert_same_rotation(decoded, target, atol=3e-5)
    assert np.all(np.sum(decoded * current, axis=-1) >= -1e-6)  # same hemisphere as the current rotation


@settings(**SETTINGS)
@given(rotation_vectors(), unit_quaternions())
def test_rotation_vector_round_trip(rotvec, current):
    np.testing.assert_allclose(encode_rotation(decode_rotation(rotvec, current), current), rotvec, atol=3e-5)


def test_pca_recovers_two_orthogonal_directions():
    rng = np.random.default_rng(0)
    basis, _ = np.linalg.qr(rng.normal(size=(16, 16)))
    u1, u2 = basis[:, 0], basis[:, 1]
    a = np.tile([1.0, -1.0, 1.0, -1.0], 25)  # zero mean, unit variance, orthogonal to b
    b = np.tile([1.0, 1.0, -1.0, -1.0], 25)
    mean = rng.normal(size=16)
    joints = mean + 3.0 * a[:, None] * u1 + b[:, None] * u2
    pca = fit_pca(joints)
    np.testing.assert_allclose(np.abs(np.asarray(pca.components[:2]) @ np.stack([u1, u2]).T), np.eye(2), atol=1e-5)
    np.testing.assert_allclose(pca.explained_variance_ratio[:2], [0.9, 0.1], atol=1e-6)
    np.testing.assert_allclose(np.sum(pca.explained_variance_ratio[:2]), 1.0, atol=1e-6)
    np.testing.assert_allclose(pca.mean, mean, atol=1e-5)
    two = pca.top(2)
    z = pca_encode(two, joints.astype(np.float32))
    np.testing.assert_allclose(np.abs(z[:, 0]), 3.0, atol=1e-4)
    np.testing.assert_allclose(pca_decode(two, z), joints, atol=1e-4)


def test_pca_spectrum_and_orthonormal_components():
    pca = PCA.from_json(STATS["hand_pca"])
    ratio = np.asarray(pca.explained_variance_ratio)
    assert ratio.shape == (16,) and np.all(np.diff(ratio) <= 1e-7)
    np.testing.assert_allclose(ratio.sum(), 1.0, atol=1e-6)
    assert ratio[:3].sum() > 0.99  # the fixture's joints live on a 3-D subspace plus noise
    components = np.asarray(pca.components)
    np.testing.assert_allclose(components @ components.T, np.eye(16), atol=1e-5)
    top = pca.top(4)
    assert top.n_components == 4 and top.explained_variance_ratio.shape == (16,)
    restored = PCA.from_json(json.loads(json.dumps(top.to_json())))
    np.testing.assert_array_equal(restored.components, top.components)


def test_pca_rejects_bad_input():
    with pytest.raises(ValueError, match="zero variance"):
        fit_pca(np.ones((10, 16)))
    with pytest.raises(ValueError, match=r"n_components must be in 1..16"):
        fit_pca(np.random.default_rng(0).normal(size=(10, 16)), 17)
    with pytest.raises(ValueError, match=r"stats.json\['hand_pca'\]: missing fields \['explained_variance_ratio'\]"):
        PCA.from_json({"mean": [0.0] * 16, "components": [[0.0] * 16]}, "stats.json['hand_pca']")
    with pytest.raises(ValueError, match=r"got mean \(16,\), components \(1, 15\)"):
        PCA.from_json({"mean": [0.0] * 16, "components": [[0.0] * 15], "explained_variance_ratio": [0.0] * 16})


@pytest.mark.parametrize("kind", ["compact", "identity"])
@pytest.mark.parametrize("normalization", ["bounds", "gaussian"])
@settings(**SETTINGS)
@given(data=st.data())
def test_codec_round_trip(kind, normalization, data):
    codec = ActionCodec.from_stats(STATS, kind, n_components=16, normalization=normalization)
    assert codec.dim == (22 if kind == "compact" else 23)
    state = data.draw(raw_vectors(batch=(2,)))
    raw = data.draw(raw_vectors(batch=(2, 3)))
    encoded = jit_encode(codec, raw, state)
    assert encoded.shape == (2, 3, codec.dim)
    decoded = np.asarray(jit_decode(codec, encoded, state))
    np.testing.assert_allclose(decoded[..., 0:3], raw[..., 0:3], atol=1e-4)
    assert_same_rotation(decoded[..., 3:7], raw[..., 3:7], atol=1e-4)
    np.testing.assert_allclose(decoded[..., 7:], raw[..., 7:], atol=1e-4)


def test_compact_codec_with_four_components_is_exact_on_the_pca_subspace():
    codec = ActionCodec.from_stats(STATS, "compact", n_components=4)
    assert codec.dim == 10 and codec.n_pca == 4
    rng = np.random.default_rng(2)
    state = random_raw(rng, (5,))
    compact = rng.normal(scale=0.1, size=(5, 16, 10)).astype(np.float32)
    raw = np.asarray(jax.jit(raw_from_compact)(compact, state[:, None, :], codec.pca))
    np.testing.assert_allclose(jax.jit(compact_actions)(raw, state[:, None, :], codec.pca), compact, atol=1e-4)
    decoded = np.asarray(jit_decode(codec, jit_encode(codec, raw, state), state))
    np.testing.assert_allclose(decoded, raw, atol=1e-4)


def test_identity_codec_renormalises_the_quaternion():
    codec = ActionCodec.from_stats(STATS, "identity")
    state = jnp.zeros(23).at[3].set(1.0)
    actions = jit_encode(codec, jnp.zeros((1, 23)).at[0, 3:7].set(jnp.array([0.0, 0.0, 3.0, 4.0])), state)
    np.testing.assert_allclose(jit_decode(codec, actions, state)[0, 3:7], [0.0, 0.0, 0.6, 0.8], atol=1e-5)


def test_codec_jits_vmaps_and_has_finite_gradients_at_zero_delta():
    codec = ActionCodec.from_stats(STATS, "compact", n_components=4)
    state = random_raw(np.random.default_rng(3), (4,))
    raw = np.repeat(state[:, None, :], 16, axis=1)  # every step equal to the state: zero deltas
    encoded = jit_encode(codec, raw, state)
    np.testing.assert_allclose(unnormalize(encoded, codec.stats)[..., :6], 0.0, atol=1e-5)
    np.testing.assert_allclose(jax.jit(jax.vmap(codec.encode))(raw, state), encoded, atol=1e-5)
    np.testing.assert_allclose(jax.jit(jax.vmap(codec.decode))(encoded, state), jit_decode(codec, encoded, state), atol=1e-5)
    for fn, x in [(lambda a: codec.decode(a, state), encoded), (lambda r: codec.encode(r, state), raw)]:
        grad = jax.jit(jax.grad(lambda x: jnp.sum(fn(x))))(jnp.asarray(x))
        assert np.all(np.isfinite(np.asarray(grad)))


def test_from_stats_errors_name_the_missing_field():
    with pytest.raises(ValueError, match=r"stats.json: missing \['hand_pca'\]"):
        ActionCodec.from_stats({k: v for k, v in STATS.items() if k != "hand_pca"}, "compact")
    with pytest.raises(ValueError, match="n_components must be in 1..16"):
        ActionCodec.from_stats(STATS, "compact", n_components=17)
    with pytest.raises(ValueError, match="kind must be one of"):
        ActionCodec.from_stats(STATS, "delta")
    with pytest.raises(ValueError, match="expected last dimension 23"):
        ActionCodec.from_stats(STATS).encode(jnp.zeros((2, 16, 22)), jnp.zeros((2, 23)))
