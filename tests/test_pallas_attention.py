"""The fused VLA-mask attention kernel (`pallas_attention`, through Pallas' interpreter on the CPU)
against XLA's attention with the dense mask after `rotary.apply_rotary`, and the decoder on it
against the decoder on XLA's."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import harness
from vla_jax.models import vla
from vla_jax.models.llama import Llama
from vla_jax.models.masking import AttentionMask
from vla_jax.models.pallas_attention import Tiling, reference, vla_attention
from vla_jax.models.rotary import apply_rotary, rotary_tables
from vla_jax.models.sizes import get_config


def fused_qkv(seed, b, t, h, g, e):
    """[B, T, H + 2G, E] projections and rotary tables of positions that skip some numbers (as
    padding leaves them: positions count real tokens only)."""
    qkv = jax.random.normal(jax.random.key(seed), (b, t, h + 2 * g, e))
    positions = jnp.cumsum(jax.random.bernoulli(jax.random.key(seed + 1), 0.8, (b, t)), axis=1)
    return qkv, rotary_tables(positions, e, 10000.0)


def test_rotary_turns_each_half_pair_by_its_angle():
    """Closed form at E = 2: one frequency (1), so position p turns (x, y) by p radians; E = 4
    adds frequency 1 / sqrt(10000) = 0.01 for the second pair. Norms are kept."""
    cos, sin = rotary_tables(jnp.array([[0, 1, 2]]), 2, 10000.0)
    x = jnp.array([1.0, 0.0]).reshape(1, 1, 1, 2).repeat(3, axis=1)
    turned = apply_rotary(x, cos, sin)[0, :, 0]
    np.testing.assert_allclose(turned, [[1, 0], [np.cos(1), np.sin(1)], [np.cos(2), np.sin(2)]], rtol=1e-6, atol=1e-7)
    cos, sin = rotary_tables(jnp.array([[3]]), 4, 10000.0)
    np.testing.assert_allclose(cos[0, 0], np.cos([3.0, 0.03]), rtol=1e-6)
    y = jax.random.normal(jax.random.key(0), (1, 1, 2, 4))
    np.testing.assert_allclose(jnp.linalg.norm(apply_rotary(y, cos, sin), axis=-1), jnp.linalg.norm(y, axis=-1), rtol=1e-6)


def test_the_mask_family_in_dense_form():
    """Causal with a bidirectional tail of 2 and key 1 invalid, written out by hand."""
    mask = AttentionMask(jnp.array([[True, False, True, True, True]]), tail=2)
    expected = np.array([[1, 0, 0, 0, 0],
                         [1, 0, 0, 0, 0],
                         [1, 0, 1, 0, 0],
                         [1, 0, 1, 1, 1],
                         [1, 0, 1, 1, 1]], bool)
    np.testing.assert_array_equal(mask.dense()[0, 0], expected)
    np.testing.assert_array_equal(mask.dense(queries=2)[0, 0], expected[-2:])


@pytest.mark.parametrize("b, nq, nk, h, g, e, tail, tiling", [
    (2, 45, 45, 4, 2, 32, 7, Tiling(16, 16)),    # lengths no multiple of the blocks; grouped heads
    (1, 10, 45, 2, 2, 16, 10, Tiling(16, 32)),   # the last layer's queries: the action block only
    (1, 70, 70, 2, 1, 32, 0, Tiling(32, 16)),    # plain causal (the language model)
    (1, 33, 33, 1, 1, 16, 33, Tiling(16, 16)),   # every query sees every key
])
def test_the_kernel_computes_xlas_masked_attention(b, nq, nk, h, g, e, tail, tiling):
    qkv, rotary = fused_qkv(0, b, nk, h, g, e)
    valid = jax.random.bernoulli(jax.random.key(1), 0.8, (b, nk)).at[:, 0].set(True)  # padding keys
    mask = AttentionMask(valid, tail)
    out = vla_attention(qkv, rotary, mask, g, nq, tiling)
    assert out.shape == (b, nq, h, e)
    np.testing.assert_allclose(out, reference(qkv, rotary, mask, g, nq), rtol=2e-5, atol=2e-5)


def test_the_reference_is_dense_attention_of_the_rotated_heads():
    """`reference` against the attention written out with numpy: softmax over the allowed keys of
    q.k / sqrt(E), each query head on its group's key/value head."""
    b, t, h, g, e, tail = 1, 6, 2, 1, 4, 2
    qkv, rotary = fused_qkv(3, b, t, h, g, e)
    mask = AttentionMask(jnp.ones((b, t), bool).at[0, 1].set(False), tail)
    q, k, v = (np.asarray(x) for x in jnp.split(qkv, [h, h + g], axis=2))
    q, k = (np.asarray(apply_rotary(jnp.asarray(x), *rotary)) for x in (q, k))
    allowed = np.asarray(mask.dense())[0, 0]
    expected = np.zeros((b, t, h, e))
    for head in range(h):
        scores = np.where(allowed, q[0, :, head] @ k[0, :, 0].T / np.sqrt(e), -np.inf)
        weights = np.exp(scores - scores.max(1, keepdims=True))
        expected[0, :, head] = (weights / weights.sum(1, keepdims=True)) @ v[0, :, 0]
    np.testing.assert_allclose(reference(qkv, rotary, mask, g), expected, rtol=1e-5, atol=1e-6)


def test_the_kernels_gradient_is_xlas():
    qkv, rotary = fused_qkv(2, 1, 20, 2, 1, 16)
    mask = AttentionMask(jnp.ones((1, 20), bool).at[0, 5].set(False), tail=6)
    loss = lambda attend: lambda qkv, cos, sin: jnp.sum(jnp.sin(attend(qkv, (cos, sin), mask, 1, 12)))
    kernel = lambda *a: vla_attention(*a, tiling=Tiling(16, 16))
    ours = jax.grad(loss(kernel), argnums=(0, 1, 2))(qkv, *rotary)
    theirs = jax.grad(loss(reference), argnums=(0, 1, 2))(qkv, *rotary)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_bad_shapes_are_refused_with_the_expected_form():
    qkv, rotary = fused_qkv(0, 1, 8, 2, 2, 24)
    with pytest.raises(ValueError, match="head dim 24 must be a power of 2"):
        vla_attention(qkv, rotary, AttentionMask(jnp.ones((1, 8), bool)), 2)
    qkv, rotary = fused_qkv(0, 1, 8, 2, 2, 16)
    with pytest.raises(ValueError, match="head dim 16 must be a power of 2 of at least 32 on the GPU"):
        vla_attention(qkv, rotary, AttentionMask(jnp.ones((1, 8), bool)), 2, interpret=False)
    with pytest.raises(ValueError, match=r"key_valid must be \[B, T\] = \[1, 8\]"):
        vla_attention(qkv, rotary, AttentionMask(jnp.ones((1, 7), bool)), 2)
    with pytest.raises(ValueError, match="6 heads must be H query heads \\+ 2 x 3 key/value heads"):
        vla_attention(qkv, rotary, AttentionMask(jnp.ones((1, 8), bool)), 3)
    with pytest.raises(ValueError, match=r"rotary cos must be \[B, T, E/2\] = \[1, 8, 8\]"):
        vla_attention(qkv, (rotary[0][..., :4], rotary[1]), AttentionMask(jnp.ones((1, 8), bool)), 2)
    with pytest.raises(ValueError, match="block_q must be a power of 2"):
        Tiling(block_q=48)


def test_the_vla_decoder_on_the_kernel_equals_it_on_xla():
    """The tiny VLA's LLM with the VLA sequence's mask (padded prompt, action tail), every layer
    and the serving layout's last layer on the action block only."""
    config = get_config("tiny").llm
    token_mask = jnp.array([[True, True, False, True], [True, True, True, True]])
    positions, mask = vla.attention_layout(token_mask, prefix_length=9, num_action_tokens=6)
    x = jax.random.normal(jax.random.key(0), (2, 19, config.width))
    params = harness.random_params(jax.eval_shape(lambda: Llama(config, get_config("tiny").lora).init(
        jax.random.key(1), x, positions, mask)), seed=2, scale=0.1)
    for layout in ({}, {"last_layer_queries": 6}):
        xla, kernel = (dataclasses.replace(config, attention=attention, **layout) for attention in ("xla", "pallas"))
        outs = [Llama(c, get_config("tiny").lora).apply(params, x, positions, mask) for c in (xla, kernel)]
        assert outs[0].shape == (2, layout.get("last_layer_queries", 19), config.width)
        np.testing.assert_allclose(outs[1], outs[0], rtol=1e-4, atol=1e-4)
