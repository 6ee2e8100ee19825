"""LLaMA-2 decoder: RMSNorm, rotary position embeddings, SwiGLU, grouped-query attention.

Array letters: B batch, T tokens, D width, N query heads, G key/value heads, E head width, V vocab.

The layout follows transformers' `LlamaForCausalLM` (rotary embedding by `rotate_half` over the two
halves of each head, which is how HF checkpoints store q/k). The decoder takes input embeddings,
positions and an attention mask (`masking.AttentionMask`), so the VLA can build its own sequence
and mask (vla.py);
`logits` adds the LM head for the standalone language model. Layers are either unrolled
(`layers_0`, `layers_1`, ...) or one `lax.scan` over stacked weights (`layers`, leading axis =
layer) with optional rematerialisation, by config (`to_layer_layout` converts between the two).
Serving fuses each layer's q/k/v and gate/up projections into one product each
(`fused_projections`, built from trained weights by `fuse_projections`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import traverse_util

from vla_jax.models.lora import LORA_LEAVES, Dense, LoRAConfig
from vla_jax.models.masking import AttentionMask
from vla_jax.models.pallas_attention import vla_attention


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
    vocab_size: int
    width: int
    depth: int
    heads: int
    kv_heads: int
    mlp_dim: int
    rope_theta: float = 10000.0
    norm_eps: float = 1e-5
    scan_layers: bool = False
    remat_policy: str | None = None  # a name in jax.checkpoint_policies, e.g. "nothing_saveable"
    # The attention's implementation: jax.nn.dot_product_attention's None (JAX's default, XLA's,
    # which materialises the T x T scores), "xla" or "cudnn" (the fused flash kernel; GPU,
    # bf16/fp16 only; the mask as a dense bias), or "pallas" (`pallas_attention`: the mask computed
    # in the kernel; GPU through Triton, the CPU through Pallas' interpreter; gradients through
    # XLA's attention).
    attention: str | None = None
    # q/k/v as one `qkv_proj` and gate/up as one `gate_up_proj` product: the serving layout
    # (`fuse_projections` builds it from trained weights). Training keeps them apart, so each
    # projection carries its own LoRA adapter as PEFT's do.
    fused_projections: bool = False
    # The last layer's queries (and so its attention output and MLP) for only the last N tokens,
    # and the decoder's output [B, N, D]: the serving layout when only the VLA's action block is
    # read (the other tokens' last-layer states feed nothing). None: every token.
    last_layer_queries: int | None = None

    def __post_init__(self):
        if self.width % self.heads or self.heads % self.kv_heads:
            raise ValueError(f"LlamaConfig: width {self.width}, heads {self.heads}, kv_heads {self.kv_heads} "
                             "must satisfy width % heads == 0 and heads % kv_heads == 0")
        if self.attention not in (None, "xla", "cudnn", "pallas"):
            raise ValueError(f"LlamaConfig: attention {self.attention!r} must be None, 'xla', 'cudnn' or 'pallas'")
        if self.last_layer_queries is not None and (self.scan_layers or self.remat_policy is not None
                                                    or self.last_layer_queries < 1):
            raise ValueError(f"LlamaConfig: last_layer_queries {self.last_layer_queries} is a serving layout: it needs "
                             "unrolled layers (scan_layers=False), no remat_policy and a positive count")
        if self.remat_policy is not None and not hasattr(jax.checkpoint_policies, self.remat_policy):
            raise ValueError(f"LlamaConfig: remat_policy {self.remat_policy!r} is not in jax.checkpoint_policies")

    @property
    def head_dim(self) -> int:
        return self.width // self.heads


class RMSNorm(nn.Module):
    eps: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weight = self.param("weight", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (weight * normed).astype(x.dtype)


def rotary_tables(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """[B, T] integer positions -> cos, sin of shape [B, T, 1, E] (both halves share frequencies)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)[:, :, None, :]
    return jnp.cos(angles), jnp.sin(angles)


def apply_rotary(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    x32 = x.astype(jnp.float32)
    first, second = jnp.split(x32, 2, axis=-1)
    rotated = jnp.concatenate([-second, first], axis=-1)
    return (x32 * cos + rotated * sin).astype(x.dtype)


class Attention(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array, rotary: tuple[jax.Array, jax.Array], mask: AttentionMask | jax.Array,
                 queries: int | None = None) -> jax.Array:
        """[B, T, D] -> [B, T, D], or [B, queries, D]: the last `queries` tokens' outputs only
        (keys and values still span every token). `mask`: the AttentionMask for "pallas", else
        its dense [B, 1, T, T] form (`Llama` builds it once for every layer)."""
        cfg = self.config
        b, t, _ = x.shape
        e = cfg.head_dim
        if cfg.fused_projections:
            qkv = Dense((cfg.heads + 2 * cfg.kv_heads) * e, self.lora, use_bias=False, dtype=self.dtype,
                        name="qkv_proj")(x)
            q, k, v = jnp.split(qkv, [cfg.heads * e, (cfg.heads + cfg.kv_heads) * e], axis=-1)
        else:
            q = Dense(cfg.heads * e, self.lora, use_bias=False, dtype=self.dtype, name="q_proj")(x)
            k = Dense(cfg.kv_heads * e, self.lora, use_bias=False, dtype=self.dtype, name="k_proj")(x)
            v = Dense(cfg.kv_heads * e, self.lora, use_bias=False, dtype=self.dtype, name="v_proj")(x)
        cos, sin = rotary
        k = apply_rotary(k.reshape(b, t, cfg.kv_heads, e), cos, sin)
        v = v.reshape(b, t, cfg.kv_heads, e)
        if queries is not None:
            q, cos, sin = q[:, -queries:], cos[:, -queries:], sin[:, -queries:]
        tq = q.shape[1]
        q = apply_rotary(q.reshape(b, tq, cfg.heads, e), cos, sin)
        if cfg.attention == "pallas":
            attended = vla_attention(q, k, v, mask)
        else:
            attended = jax.nn.dot_product_attention(q, k, v, mask=mask[:, :, t - tq:], implementation=cfg.attention)
        return Dense(cfg.width, self.lora, use_bias=False, dtype=self.dtype, name="o_proj")(
            attended.reshape(b, tq, cfg.heads * e))


class SwiGLU(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        if cfg.fused_projections:
            gate, up = jnp.split(Dense(2 * cfg.mlp_dim, self.lora, use_bias=False, dtype=self.dtype,
                                       name="gate_up_proj")(x), 2, axis=-1)
        else:
            gate = Dense(cfg.mlp_dim, self.lora, use_bias=False, dtype=self.dtype, name="gate_proj")(x)
            up = Dense(cfg.mlp_dim, self.lora, use_bias=False, dtype=self.dtype, name="up_proj")(x)
        return Dense(cfg.width, self.lora, use_bias=False, dtype=self.dtype, name="down_proj")(jax.nn.silu(gate) * up)


class LlamaBlock(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array, rotary: tuple[jax.Array, jax.Array], mask: AttentionMask | jax.Array,
                 queries: int | None = None):
        """`queries`: compute only the last `queries` tokens' outputs (see Attention)."""
        cfg = self.config
        attended = Attention(cfg, self.lora, self.dtype, name="attn")(
            RMSNorm(cfg.norm_eps, name="attn_norm")(x), rotary, mask, queries)
        x = (x if queries is None else x[:, -queries:]) + attended
        x = x + SwiGLU(cfg, self.lora, self.dtype, name="mlp")(RMSNorm(cfg.norm_eps, name="mlp_norm")(x))
        return x, None


class Llama(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig
    dtype: Any = jnp.float32

    def setup(self):
        cfg = self.config
        block = LlamaBlock
        if cfg.remat_policy is not None:
            block = nn.remat(block, policy=getattr(jax.checkpoint_policies, cfg.remat_policy), prevent_cse=not cfg.scan_layers)
        if cfg.scan_layers:
            self.layers = nn.scan(block, variable_axes={"params": 0}, split_rngs={"params": True},
                                  in_axes=(nn.broadcast, nn.broadcast), length=cfg.depth)(cfg, self.lora, self.dtype)
        else:
            self.layers = [block(cfg, self.lora, self.dtype) for _ in range(cfg.depth)]
        self.embed_tokens = nn.Embed(cfg.vocab_size, cfg.width, embedding_init=nn.initializers.normal(0.02))
        self.norm = RMSNorm(cfg.norm_eps)
        # The output head is a frozen part of the language model; LoRA targets the decoder only.
        self.lm_head = nn.Dense(cfg.vocab_size, use_bias=False, dtype=self.dtype)

    def embed(self, tokens: jax.Array) -> jax.Array:
        """[B, T] int -> [B, T, D]."""
        return self.embed_tokens(tokens).astype(self.dtype)

    def __call__(self, embeddings: jax.Array, positions: jax.Array, mask: AttentionMask) -> jax.Array:
        """[B, T, D] inputs, [B, T] positions, the attention mask -> [B, T, D] final hidden
        ([B, last_layer_queries, D], the last tokens', when the config sets it)."""
        cfg = self.config
        rotary = rotary_tables(positions, cfg.head_dim, cfg.rope_theta)
        if cfg.attention != "pallas":
            mask = mask.dense()
        x = embeddings.astype(self.dtype)
        if cfg.scan_layers:
            x, _ = self.layers(x, rotary, mask)
        else:
            for i, layer in enumerate(self.layers):
                x, _ = layer(x, rotary, mask, cfg.last_layer_queries if i == cfg.depth - 1 else None)
        return self.norm(x)

    def logits(self, hidden: jax.Array) -> jax.Array:
        return self.lm_head(hidden).astype(jnp.float32)

    def causal_lm(self, tokens: jax.Array, token_mask: jax.Array) -> jax.Array:
        """The standalone language model: right-padded [B, T] tokens -> [B, T, V] logits."""
        positions = jnp.broadcast_to(jnp.arange(tokens.shape[1]), tokens.shape)
        return self.logits(self(self.embed(tokens), positions, AttentionMask(token_mask)))


def to_layer_layout(llm_params: dict, scan_layers: bool) -> dict:
    """Convert a Llama parameter tree between unrolled (`layers_i`) and scanned (`layers`) layouts."""
    flat = traverse_util.flatten_dict(llm_params)
    unrolled = {k: v for k, v in flat.items() if k[0].startswith("layers_")}
    stacked = {k: v for k, v in flat.items() if k[0] == "layers"}
    rest = {k: v for k, v in flat.items() if not k[0].startswith("layers")}
    if scan_layers and unrolled:
        depth = 1 + max(int(k[0].split("_")[1]) for k in unrolled)
        leaves = {k[1:] for k in unrolled}
        rest.update({("layers",) + leaf: jnp.stack([unrolled[(f"layers_{i}",) + leaf] for i in range(depth)])
                     for leaf in leaves})
    elif not scan_layers and stacked:
        for key, value in stacked.items():
            rest.update({(f"layers_{i}",) + key[1:]: value[i] for i in range(value.shape[0])})
    else:
        rest.update(unrolled | stacked)
    return traverse_util.unflatten_dict(rest)


# The fused serving projections and the trained ones they join, in output order.
FUSED_PROJECTIONS = {("attn", "qkv_proj"): ("q_proj", "k_proj", "v_proj"),
                     ("mlp", "gate_up_proj"): ("gate_proj", "up_proj")}


def fuse_projections(llm_params: dict) -> dict:
    """The `fused_projections` layout of a Llama tree (either layer layout): each layer's q/k/v
    kernels joined along the output axis into `qkv_proj`, gate/up into `gate_up_proj`. Merge LoRA
    first (`lora.merge_lora`): one adapter per fused product is not the model that was trained."""
    flat = traverse_util.flatten_dict(llm_params)
    adapters = ["/".join(k) for k in flat if k[-1] in LORA_LEAVES]
    if adapters:
        raise ValueError(f"fuse_projections: LoRA adapters present ({adapters[0]}, ...); merge them first")
    fused = dict(flat)
    for key in flat:
        for (block, name), parts in FUSED_PROJECTIONS.items():
            if key[-3:] == (block, parts[0], "kernel"):
                layer = key[:-2]
                fused[layer + (name, "kernel")] = jnp.concatenate(
                    [fused.pop(layer + (part, "kernel")) for part in parts], axis=-1)
    return traverse_util.unflatten_dict(fused)
