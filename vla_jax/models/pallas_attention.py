"""The VLA's attention as one fused GPU kernel (Pallas, Triton backend).

The mask is the decoder's (`masking.AttentionMask`, OFT parallel decoding): causal, except that
the last `tail` positions (the action block) see every key; keys marked invalid (prompt padding)
are seen by no query. cuDNN's flash kernel can only take that mask as a dense [T, T] bias, which
it reads for every tile and never skips; here the mask is computed from positions inside the
kernel, and each query block stops at the last key it may see (a prefix block's causal edge), so
the prefix's upper triangle costs nothing. A query that sees no valid key at all (never the
VLA's: every query sees BOS) gets a mean of values, not NaN.

Array letters: B batch, T keys (the whole sequence), Q queries (the sequence's last Q positions,
Q <= T; `LlamaConfig.last_layer_queries`), H query heads, G key/value heads, E head dim.

Flash attention's online softmax (running max and sum per query row, float32), the probabilities
cast to the values' dtype for the second product, both products accumulated in float32.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from vla_jax.models.masking import AttentionMask

# A finite stand-in for -inf: a masked logit's exp2 underflows to 0, and a block whose keys are all
# masked for a row gives no NaN (its running max stays finite).
_MASKED = -1e30


@dataclasses.dataclass(frozen=True)
class Tiling:
    """Tile sizes and Triton launch parameters (powers of 2; `block_q` >= 16 for the GPU's dot).
    The defaults were measured at the `paper` size's 706 tokens on an H100: 128 x 128 with 8 warps,
    the fastest kernel alone (46.7 against 48.8 us), was no faster in the model (19.88 against
    19.67 ms a 2-image call)."""

    block_q: int = 64
    block_k: int = 64
    num_warps: int = 4
    num_stages: int = 2

    def __post_init__(self):
        for name in ("block_q", "block_k"):
            size = getattr(self, name)
            if size < 16 or size & (size - 1):
                raise ValueError(f"Tiling: {name} must be a power of 2 of at least 16, got {size}")


def _kernel(q_ref, k_ref, v_ref, valid_ref, o_ref, *, tiling: Tiling, num_keys: int, num_queries: int,
            tail: int):
    """One (query block, batch row, head): q_ref [Q, E], k_ref / v_ref [T, E], valid_ref [T] int32."""
    block_q, block_k = tiling.block_q, tiling.block_k
    # The last query blocks (the action block's, which see every key) are the longest: launched first.
    first = (pl.num_programs(0) - 1 - pl.program_id(0)) * block_q
    rows = first + jnp.arange(block_q)  # query index in [0, Q)
    in_range = rows < num_queries
    position = rows + (num_keys - num_queries)  # the query's position in the sequence
    sees_all = position >= num_keys - tail
    q = plgpu.load(q_ref.at[pl.ds(first, block_q), :], mask=in_range[:, None], other=0.0)
    scale = math.log2(math.e) / math.sqrt(q.shape[-1])  # softmax in base 2

    def step(block, carry):
        acc, running_max, running_sum = carry
        start = block * block_k
        keys = start + jnp.arange(block_k)
        key_in = keys < num_keys
        k = plgpu.load(k_ref.at[pl.ds(start, block_k), :], mask=key_in[:, None], other=0.0)
        v = plgpu.load(v_ref.at[pl.ds(start, block_k), :], mask=key_in[:, None], other=0.0)
        valid = plgpu.load(valid_ref.at[pl.ds(start, block_k)], mask=key_in, other=0) != 0
        logits = plgpu.dot(q, k, trans_b=True) * scale
        allowed = ((keys[None, :] <= position[:, None]) | sees_all[:, None]) & valid[None, :]
        logits = jnp.where(allowed, logits, _MASKED)
        new_max = jnp.maximum(running_max, jnp.max(logits, axis=1))
        correction = jnp.exp2(running_max - new_max)
        p = jnp.exp2(logits - new_max[:, None])
        running_sum = running_sum * correction + jnp.sum(p, axis=1)
        acc = acc * correction[:, None] + plgpu.dot(p.astype(v.dtype), v)
        return acc, new_max, running_sum

    # The last key any row of this block sees: the whole sequence once a row is in the tail,
    # else the block's last position (causal).
    last_position = jnp.minimum(first + block_q, num_queries) - 1 + (num_keys - num_queries)
    end = jnp.where(last_position >= num_keys - tail, num_keys, last_position + 1)
    blocks = lax.div(end + block_k - 1, block_k)
    init = (jnp.zeros((block_q, q.shape[-1]), jnp.float32), jnp.full((block_q,), _MASKED, jnp.float32),
            jnp.zeros((block_q,), jnp.float32))
    acc, _, running_sum = lax.fori_loop(0, blocks, step, init)
    out = acc / running_sum[:, None]
    plgpu.store(o_ref.at[pl.ds(first, block_q), :], out.astype(o_ref.dtype), mask=in_range[:, None])


def vla_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: AttentionMask, tiling: Tiling = Tiling(),
                  interpret: bool | None = None) -> jax.Array:
    """q [B, Q, H, E], k / v [B, T, G, E] -> [B, Q, H, E] in q's dtype.

    The queries are the sequence's last Q positions; query position i sees key j iff
    mask.key_valid[b, j] and (j <= i or i >= T - mask.tail). The scale is 1 / sqrt(E), as
    jax.nn.dot_product_attention's. `interpret` (None: on the CPU) runs the kernel through Pallas'
    interpreter. The gradient is XLA's dense attention's (`reference`): the kernel is the forward."""
    b, nq, h, e = q.shape
    nk, g = k.shape[1], k.shape[2]
    if k.shape != (b, nk, g, e) or v.shape != k.shape:
        raise ValueError(f"vla_attention: k and v must be [B, T, G, E] = [{b}, T, G, {e}], got {k.shape} and {v.shape}")
    if h % g:
        raise ValueError(f"vla_attention: {h} query heads are not a multiple of {g} key/value heads")
    if nq > nk:
        raise ValueError(f"vla_attention: {nq} queries for {nk} keys; the queries are the sequence's last positions")
    if e & (e - 1) or e < 16:
        raise ValueError(f"vla_attention: head dim {e} must be a power of 2 of at least 16")
    if mask.key_valid.shape != (b, nk):
        raise ValueError(f"vla_attention: mask.key_valid must be [B, T] = [{b}, {nk}], got {mask.key_valid.shape}")
    if not 0 <= mask.tail <= nk:
        raise ValueError(f"vla_attention: mask.tail {mask.tail} must be in [0, {nk}]")
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    return _attend(q, k, v, mask.key_valid.astype(jnp.int32), mask.tail, tiling, interpret)


def reference(q: jax.Array, k: jax.Array, v: jax.Array, mask: AttentionMask) -> jax.Array:
    """The same attention through XLA's dense implementation."""
    return jax.nn.dot_product_attention(q, k, v, mask=mask.dense(q.shape[1]), implementation="xla")


def _forward(q, k, v, key_valid, tail, tiling, interpret):
    b, nq, h, e = q.shape
    nk, group = k.shape[1], h // k.shape[2]
    kernel = functools.partial(_kernel, tiling=tiling, num_keys=nk, num_queries=nq, tail=tail)
    seq = lambda length, head: pl.BlockSpec((None, length, None, e), lambda i, n, m: (n, 0, head(m), 0))
    return pl.pallas_call(
        kernel,
        grid=(pl.cdiv(nq, tiling.block_q), b, h),
        in_specs=[seq(nq, lambda m: m), seq(nk, lambda m: m // group), seq(nk, lambda m: m // group),
                  pl.BlockSpec((None, nk), lambda i, n, m: (n, 0))],
        out_specs=seq(nq, lambda m: m),
        out_shape=jax.ShapeDtypeStruct(q.shape, q.dtype),
        compiler_params=plgpu.CompilerParams(num_warps=tiling.num_warps, num_stages=tiling.num_stages),
        interpret=interpret,
        name="vla_attention",
    )(q, k, v, key_valid)


_attend = jax.custom_vjp(_forward, nondiff_argnums=(4, 5, 6))


def _attend_fwd(q, k, v, key_valid, tail, tiling, interpret):
    return _forward(q, k, v, key_valid, tail, tiling, interpret), (q, k, v, key_valid)


def _attend_bwd(tail, tiling, interpret, residuals, grad):
    q, k, v, key_valid = residuals
    _, pullback = jax.vjp(lambda q, k, v: reference(q, k, v, AttentionMask(key_valid, tail)), q, k, v)
    return (*pullback(grad), None)


_attend.defvjp(_attend_fwd, _attend_bwd)
