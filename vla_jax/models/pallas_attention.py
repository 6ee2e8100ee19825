"""The VLA's attention as one fused GPU kernel (Pallas, Triton backend), from the fused q/k/v
projection's output to the attended values, rotary embedding included.

The mask is the decoder's (`masking.AttentionMask`, OFT parallel decoding): causal, except that
the last `tail` positions (the action block) see every key; keys marked invalid (prompt padding)
are seen by no query. cuDNN's flash kernel can only take that mask as a dense [T, T] bias, which
it reads for every tile and never skips; here the mask is computed from positions inside the
kernel, and each query block stops at the last key it may see (a prefix block's causal edge), so
the prefix's upper triangle costs nothing. A query that sees no valid key at all (never the
VLA's: every query sees BOS) gets a mean of values, not NaN.

The kernel reads each head's queries, keys and values where the fused projection wrote them
([B, T, H + 2G, E], heads in q, k, v order) and turns q and k by their rotary angles as it loads
them (`rotary.rotate`, float32, rounded to the input dtype as `rotary.apply_rotary` does): no
split or rotated copy of q, k and v is written between the projection and the attention (in
call 24's profile those were three kernels a layer, ~13 us together).

Array letters: B batch, T keys (the whole sequence), Q queries (the sequence's last Q positions,
Q <= T; `LlamaConfig.last_layer_queries`), H query heads, G key/value heads, E head dim.

Flash attention's online softmax (running max and sum per query row, float32), the probabilities
cast to the values' dtype for the second product, both products accumulated in float32 (the
scores as the sum of the two half-heads' products).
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
from vla_jax.models.rotary import apply_rotary, rotate

# A finite stand-in for -inf: a masked logit's exp2 underflows to 0, and a block whose keys are all
# masked for a row gives no NaN (its running max stays finite).
_MASKED = -1e30


@dataclasses.dataclass(frozen=True)
class Tiling:
    """Tile sizes and Triton launch parameters (powers of 2; `block_q` >= 16 for the GPU's dot).
    The defaults were measured at the `paper` size's 706 tokens on an H100: 128 x 128 with 8 warps,
    the fastest kernel alone (46.7 against 48.8 us, call 24), was no faster in the model (19.88
    against 19.67 / 19.72 ms a 2-image call, call 25; docs/PERFORMANCE.md)."""

    block_q: int = 64
    block_k: int = 64
    num_warps: int = 4
    num_stages: int = 2

    def __post_init__(self):
        for name in ("block_q", "block_k"):
            size = getattr(self, name)
            if size < 16 or size & (size - 1):
                raise ValueError(f"Tiling: {name} must be a power of 2 of at least 16, got {size}")


def _kernel(q_ref, k_ref, v_ref, cos_ref, sin_ref, valid_ref, o_ref, *, tiling: Tiling, num_keys: int,
            num_queries: int, tail: int):
    """One (query block, batch row, head): q_ref / k_ref / v_ref [T, E] (the head's columns of the
    fused projection), cos_ref / sin_ref [T, E/2] float32, valid_ref [T] int32, o_ref [Q, E]."""
    block_q, block_k = tiling.block_q, tiling.block_k
    half = q_ref.shape[-1] // 2
    offset = num_keys - num_queries  # the first query's position
    # The last query blocks (the action block's, which see every key) are the longest: launched first.
    first = (pl.num_programs(0) - 1 - pl.program_id(0)) * block_q
    rows = first + jnp.arange(block_q)  # query index in [0, Q)
    in_range = rows < num_queries
    position = rows + offset  # the query's position in the sequence
    sees_all = position >= num_keys - tail

    def load_turned(ref, start, size, row_in):  # rows [start, start + size) of a q or k head, rotated
        at = pl.ds(start, size)
        first_half, second_half = (plgpu.load(ref.at[at, pl.ds(i * half, half)], mask=row_in[:, None], other=0.0)
                                   for i in (0, 1))
        cos, sin = (plgpu.load(table.at[at, :], mask=row_in[:, None], other=0.0) for table in (cos_ref, sin_ref))
        return tuple(x.astype(ref.dtype) for x in rotate(first_half, second_half, cos, sin))

    q_first, q_second = load_turned(q_ref, offset + first, block_q, in_range)
    scale = math.log2(math.e) / math.sqrt(2 * half)  # softmax in base 2

    def step(block, carry):
        acc, running_max, running_sum = carry
        start = block * block_k
        keys = start + jnp.arange(block_k)
        key_in = keys < num_keys
        k_first, k_second = load_turned(k_ref, start, block_k, key_in)
        v = plgpu.load(v_ref.at[pl.ds(start, block_k), :], mask=key_in[:, None], other=0.0)
        valid = plgpu.load(valid_ref.at[pl.ds(start, block_k)], mask=key_in, other=0) != 0
        logits = (plgpu.dot(q_first, k_first, trans_b=True) + plgpu.dot(q_second, k_second, trans_b=True)) * scale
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
    last_position = jnp.minimum(first + block_q, num_queries) - 1 + offset
    end = jnp.where(last_position >= num_keys - tail, num_keys, last_position + 1)
    blocks = lax.div(end + block_k - 1, block_k)
    init = (jnp.zeros((block_q, 2 * half), jnp.float32), jnp.full((block_q,), _MASKED, jnp.float32),
            jnp.zeros((block_q,), jnp.float32))
    acc, _, running_sum = lax.fori_loop(0, blocks, step, init)
    out = acc / running_sum[:, None]
    plgpu.store(o_ref.at[pl.ds(first, block_q), :], out.astype(o_ref.dtype), mask=in_range[:, None])


def vla_attention(qkv: jax.Array, rotary: tuple[jax.Array, jax.Array], mask: AttentionMask, kv_heads: int,
                  queries: int | None = None, tiling: Tiling = Tiling(), interpret: bool | None = None) -> jax.Array:
    """qkv [B, T, H + 2G, E] (each token's H query heads, then G key heads, then G value heads, not
    yet rotated), rotary = (cos, sin) [B, T, E/2] (`rotary.rotary_tables`) -> [B, Q, H, E] in qkv's
    dtype, the attention of the last Q = `queries` positions (None: all T).

    Query position i sees key j iff mask.key_valid[b, j] and (j <= i or i >= T - mask.tail). The
    scale is 1 / sqrt(E), as jax.nn.dot_product_attention's. `interpret` (None: on the CPU) runs
    the kernel through Pallas' interpreter. The gradient is XLA's dense attention's (`reference`):
    the kernel is the forward."""
    b, nk, heads, e = qkv.shape
    h = heads - 2 * kv_heads
    if kv_heads < 1 or h < kv_heads or h % kv_heads:
        raise ValueError(f"vla_attention: qkv's {heads} heads must be H query heads + 2 x {kv_heads} key/value "
                         f"heads, H a multiple of {kv_heads}")
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    if e & (e - 1) or e < 2 or (e < 32 and not interpret):
        raise ValueError(f"vla_attention: head dim {e} must be a power of 2"
                         f"{'' if interpret else ' of at least 32 on the GPU (its dot takes halves of 16 or more)'}")
    for name, table in zip(("cos", "sin"), rotary):
        if table.shape != (b, nk, e // 2):
            raise ValueError(f"vla_attention: rotary {name} must be [B, T, E/2] = [{b}, {nk}, {e // 2}], got {table.shape}")
    nq = nk if queries is None else queries
    if not 0 < nq <= nk:
        raise ValueError(f"vla_attention: {nq} queries for {nk} keys; the queries are the sequence's last positions")
    if mask.key_valid.shape != (b, nk):
        raise ValueError(f"vla_attention: mask.key_valid must be [B, T] = [{b}, {nk}], got {mask.key_valid.shape}")
    if not 0 <= mask.tail <= nk:
        raise ValueError(f"vla_attention: mask.tail {mask.tail} must be in [0, {nk}]")
    cos, sin = (table.astype(jnp.float32) for table in rotary)
    return _attend(qkv, cos, sin, mask.key_valid.astype(jnp.int32), kv_heads, nq, mask.tail, tiling, interpret)


def reference(qkv: jax.Array, rotary: tuple[jax.Array, jax.Array], mask: AttentionMask, kv_heads: int,
              queries: int | None = None) -> jax.Array:
    """The same attention through `rotary.apply_rotary` and XLA's dense implementation."""
    h = qkv.shape[2] - 2 * kv_heads
    q, k, v = jnp.split(qkv, [h, h + kv_heads], axis=2)
    nq = qkv.shape[1] if queries is None else queries
    cos, sin = rotary
    q = apply_rotary(q[:, -nq:], cos[:, -nq:], sin[:, -nq:])
    return jax.nn.dot_product_attention(q, apply_rotary(k, cos, sin), v, mask=mask.dense(nq), implementation="xla")


def _forward(qkv, cos, sin, key_valid, kv_heads, nq, tail, tiling, interpret):
    b, nk, heads, e = qkv.shape
    h = heads - 2 * kv_heads
    group = h // kv_heads
    kernel = functools.partial(_kernel, tiling=tiling, num_keys=nk, num_queries=nq, tail=tail)
    column = lambda head: pl.BlockSpec((None, nk, None, e), lambda i, n, m: (n, 0, head(m), 0))
    table = pl.BlockSpec((None, nk, e // 2), lambda i, n, m: (n, 0, 0))
    return pl.pallas_call(
        kernel,
        grid=(pl.cdiv(nq, tiling.block_q), b, h),
        in_specs=[column(lambda m: m), column(lambda m: h + m // group), column(lambda m: h + kv_heads + m // group),
                  table, table, pl.BlockSpec((None, nk), lambda i, n, m: (n, 0))],
        out_specs=pl.BlockSpec((None, nq, None, e), lambda i, n, m: (n, 0, m, 0)),
        out_shape=jax.ShapeDtypeStruct((b, nq, h, e), qkv.dtype),
        compiler_params=plgpu.CompilerParams(num_warps=tiling.num_warps, num_stages=tiling.num_stages),
        interpret=interpret,
        name="vla_attention",
    )(qkv, qkv, qkv, cos, sin, key_valid)


_attend = jax.custom_vjp(_forward, nondiff_argnums=(4, 5, 6, 7, 8))


def _attend_fwd(qkv, cos, sin, key_valid, kv_heads, nq, tail, tiling, interpret):
    return _forward(qkv, cos, sin, key_valid, kv_heads, nq, tail, tiling, interpret), (qkv, cos, sin, key_valid)


def _attend_bwd(kv_heads, nq, tail, tiling, interpret, residuals, grad):
    qkv, cos, sin, key_valid = residuals
    _, pullback = jax.vjp(lambda qkv, cos, sin: reference(qkv, (cos, sin), AttentionMask(key_valid, tail),
                                                          kv_heads, nq), qkv, cos, sin)
    return (*pullback(grad), None)


_attend.defvjp(_attend_fwd, _attend_bwd)
