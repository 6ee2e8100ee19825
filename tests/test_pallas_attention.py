"""The fused VLA-mask attention kernel (`pallas_attention`, through Pallas' interpreter on the CPU)
against XLA's attention with the dense mask, and the decoder on it against the decoder on XLA's."""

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
from vla_jax.models.sizes import get_config


def qkv(seed, b, nq, nk, h, g, e):
    keys = jax.random.split(jax.random.key(seed), 3)
    return (jax.random.normal(keys[0], (b, nq, h, e)), jax.random.normal(keys[1], (b, nk, g, e)),
            jax.random.normal(keys[2], (b, nk, g, e)))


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
    q, k, v = qkv(0, b, nq, nk, h, g, e)
    valid = jax.random.bernoulli(jax.random.key(1), 0.8, (b, nk)).at[:, 0].set(True)  # padding keys
    mask = AttentionMask(valid, tail)
    out = vla_attention(q, k, v, mask, tiling)
    np.testing.assert_allclose(out, reference(q, k, v, mask), rtol=2e-5, atol=2e-5)


def test_the_kernels_gradient_is_xlas():
    q, k, v = qkv(2, 1, 20, 20, 2, 1, 16)
    mask = AttentionMask(jnp.ones((1, 20), bool).at[0, 5].set(False), tail=6)
    loss = lambda attend: lambda q, k, v: jnp.sum(jnp.sin(attend(q, k, v, mask)))
    ours = jax.grad(loss(lambda *a: vla_attention(*a, Tiling(16, 16))), argnums=(0, 1, 2))(q, k, v)
    theirs = jax.grad(loss(reference), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_bad_shapes_are_refused_with_the_expected_form():
    q, k, v = qkv(0, 1, 8, 8, 2, 2, 24)
    with pytest.raises(ValueError, match="head dim 24 must be a power of 2"):
        vla_attention(q, k, v, AttentionMask(jnp.ones((1, 8), bool)))
    q, k, v = qkv(0, 1, 8, 8, 2, 2, 16)
    with pytest.raises(ValueError, match=r"key_valid must be \[B, T\] = \[1, 8\]"):
        vla_attention(q, k, v, AttentionMask(jnp.ones((1, 7), bool)))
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
