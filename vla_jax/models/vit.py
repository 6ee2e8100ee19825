"""One Vision Transformer covering DINOv2-with-registers and SigLIP by configuration.

Array letters: B batch (images), R image side, P patches, T tokens (prefix + patches), D width.

DINOv2 ViT-L/14-reg4: a class token and 4 register tokens in front of the patches, position
embeddings on the patches only (timm's `no_embed_class`), LayerScale after both sub-blocks, exact
GELU. SigLIP So400m/14: no prefix tokens, no LayerScale, tanh-approximated GELU (the activation
big_vision trained it with). As OpenVLA does, the features are the patch tokens output by the
second-to-last block (`feature_block`), before any final norm; later blocks are still built (so
whole checkpoints load) but under `jit` their unused computation is removed.

FiLM (film.py) sits in every block between the attention and the MLP sub-blocks when a prompt
condition is given; serving computes every block's modulation in one product (`fused_film`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import traverse_util

from vla_jax.models.activations import gelu
from vla_jax.models.film import FUSED_FILM, FiLM, FusedFiLM, modulate
from vla_jax.models.lora import LORA_LEAVES, Dense, LoRAConfig


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    width: int
    depth: int
    heads: int
    mlp_dim: int
    patch: int
    image_size: int
    class_token: bool
    registers: int
    layer_scale: bool
    activation: Literal["gelu", "gelu_tanh"]
    feature_block: int = -2  # python index into the blocks; -2 = OpenVLA's second-to-last
    norm_eps: float = 1e-6
    # jax.nn.dot_product_attention's implementation (see LlamaConfig). cuDNN's flash kernel runs
    # the ViTs' 261-token forward, but its backward (needed whenever a gradient passes through the
    # ViT, as in LoRA/FiLM training) rejects that length (jax 0.11.2, H100): train with "xla" here.
    attention: str | None = None
    # Every block's FiLM gamma and beta from one product (`film.FusedFiLM`, built from trained
    # weights by `film.fuse_film`): the serving layout.
    fused_film: bool = False

    def __post_init__(self):
        if self.image_size % self.patch:
            raise ValueError(f"ViTConfig: image_size {self.image_size} is not a multiple of patch {self.patch}")
        if self.width % self.heads:
            raise ValueError(f"ViTConfig: width {self.width} is not divisible by heads {self.heads}")
        if self.attention not in (None, "xla", "cudnn"):
            raise ValueError(f"ViTConfig: attention {self.attention!r} must be None, 'xla' or 'cudnn'")
        if not -self.depth <= self.feature_block < self.depth:
            raise ValueError(f"ViTConfig: feature_block {self.feature_block} outside depth {self.depth}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch) ** 2

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.class_token) + self.registers


# Serving widens each ViT's MLP to a multiple of this (`pad_mlp`) where that adds at most 1/16 of
# its width. At SigLIP's 4304 XLA splits fc2's contraction on an H100 and so pads its kernel and
# input on every call (two copies a block, 0.35 ms a call at 2 images); the 48 zero units cost 1 %
# of SigLIP's MLP products instead. Small models (tiny, small) are left as they are.
MLP_MULTIPLE = 256
# The MLP-width axis of each leaf `pad_mlp` widens (fc2's bias is [D]: untouched).
_MLP_PAD_AXIS = {("fc1", "kernel"): 1, ("fc1", "bias"): 0, ("fc2", "kernel"): 0}


def padded_mlp_dim(mlp_dim: int) -> int:
    """The serving MLP width: the next multiple of MLP_MULTIPLE if within mlp_dim / 16, else mlp_dim."""
    padded = -(-mlp_dim // MLP_MULTIPLE) * MLP_MULTIPLE
    return padded if 16 * (padded - mlp_dim) <= mlp_dim else mlp_dim


def pad_mlp(vit_params: dict, mlp_dim: int) -> dict:
    """A ViT tree with every block's MLP widened to `mlp_dim` by zeros: fc1's kernel columns and bias,
    fc2's kernel rows. GELU(0) = 0, so the zero units add nothing and the output is unchanged.
    Merge LoRA first (`lora.merge_lora`)."""
    flat = traverse_util.flatten_dict(vit_params)
    if any(k[-1] in LORA_LEAVES for k in flat):
        raise ValueError("pad_mlp: LoRA adapters present; merge them first")
    out = dict(flat)
    for key, value in flat.items():
        axis = _MLP_PAD_AXIS.get(key[1:]) if key[0].startswith("blocks_") else None
        if axis is None:
            continue
        extra = mlp_dim - value.shape[axis]
        if extra < 0:
            raise ValueError(f"pad_mlp: {'/'.join(key)} is {value.shape[axis]} wide, more than mlp_dim {mlp_dim}")
        out[key] = jnp.pad(value, [(0, extra if a == axis else 0) for a in range(value.ndim)])
    return traverse_util.unflatten_dict(out)


def layer_norm(x: jax.Array, eps: float, name: str) -> jax.Array:
    """LayerNorm computed in float32 whatever the activation dtype."""
    return nn.LayerNorm(epsilon=eps, dtype=jnp.float32, name=name)(x.astype(jnp.float32)).astype(x.dtype)


class PatchEmbed(nn.Module):
    """Non-overlapping p x p patches -> width: a stride-p convolution (nn.Conv's parameters, kernel
    [p, p, 3, D] and bias [D], so checkpoints map unchanged) computed as one matrix product over
    the flattened patches. On a GPU a convolution runs through cuDNN outside XLA's CUDA graphs and
    split the serving call in two there; with the product the call is one graph (no latency change
    on its own: 22.40 against 22.36 ms at 2 images on an H100, same call)."""

    width: int
    patch: int
    dtype: Any

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        """[B, R, R, 3] -> [B, (R/p)^2, D]."""
        p, d = self.patch, self.width
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (p, p, 3, d), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (d,), jnp.float32)
        b, r = pixels.shape[0], pixels.shape[1]
        g = r // p
        patches = pixels.reshape(b, g, p, g, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, g * g, p * p * 3)
        out = jnp.dot(patches.astype(self.dtype), kernel.reshape(p * p * 3, d).astype(self.dtype))
        return out + bias.astype(self.dtype)


class LayerScale(nn.Module):
    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        gamma = self.param("gamma", nn.initializers.constant(1e-5), (x.shape[-1],), jnp.float32)
        return x * gamma.astype(x.dtype)


class ViTBlock(nn.Module):
    config: ViTConfig
    lora: LoRAConfig
    use_film: bool
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array, condition: jax.Array | None, modulation: jax.Array | None = None) -> jax.Array:
        """`modulation` [B, 2, D]: this block's (gamma, beta) computed by the ViT (`fused_film`);
        otherwise the block's own FiLM computes them from `condition`."""
        cfg = self.config
        b, t, d = x.shape
        h = layer_norm(x, cfg.norm_eps, "norm1")
        qkv = Dense(3 * d, self.lora, dtype=self.dtype, name="qkv")(h)
        q, k, v = jnp.split(qkv.reshape(b, t, 3, cfg.heads, d // cfg.heads), 3, axis=2)
        attended = jax.nn.dot_product_attention(q[:, :, 0], k[:, :, 0], v[:, :, 0], implementation=cfg.attention)
        h = Dense(d, self.lora, dtype=self.dtype, name="proj")(attended.reshape(b, t, d))
        if cfg.layer_scale:
            h = LayerScale(name="ls1")(h)
        x = x + h
        if self.use_film:
            gamma, beta = ((modulation[:, 0], modulation[:, 1]) if modulation is not None
                           else FiLM(d, dtype=self.dtype, name="film")(condition))
            x = modulate(x, gamma, beta)
        h = layer_norm(x, cfg.norm_eps, "norm2")
        h = Dense(cfg.mlp_dim, self.lora, dtype=self.dtype, name="fc1")(h)
        h = gelu(h, approximate=cfg.activation == "gelu_tanh")
        h = Dense(d, self.lora, dtype=self.dtype, name="fc2")(h)
        if cfg.layer_scale:
            h = LayerScale(name="ls2")(h)
        return x + h


class ViT(nn.Module):
    """[B, R, R, 3] normalised pixels + FiLM input -> [B, P, D] patch features.

    With `use_film` the FiLM input is the [B, C] prompt `condition`, or under `fused_film` either
    that or every block's `modulations` [B, depth, 2, D] computed beforehand (`film.FusedFiLM` on
    this ViT's `film` parameters: serving computes them once per prompt)."""

    config: ViTConfig
    lora: LoRAConfig
    use_film: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, pixels: jax.Array, condition: jax.Array | None = None,
                 modulations: jax.Array | None = None, stem_only: bool = False) -> jax.Array:
        """`stem_only`: the embedded tokens [B, T, D] (prefix tokens first) before the first block,
        from the stem's parameters alone (serving's paired layout runs the blocks itself)."""
        cfg = self.config
        if pixels.shape[1:] != (cfg.image_size, cfg.image_size, 3):
            raise ValueError(f"ViT: pixels of shape {pixels.shape}, expected [B, {cfg.image_size}, {cfg.image_size}, 3]")
        if modulations is not None and not (self.use_film and cfg.fused_film):
            raise ValueError("ViT: precomputed modulations need use_film and config.fused_film")
        if self.use_film and condition is None and modulations is None:
            raise ValueError("ViT: use_film is on but neither a prompt condition nor modulations were given")
        # Not a LoRA Dense: PEFT's "all-linear" adapters leave the patch embedding (a Conv2d) alone.
        x = PatchEmbed(cfg.width, cfg.patch, self.dtype, name="patch_embed")(pixels)
        b = x.shape[0]
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, cfg.num_patches, cfg.width), jnp.float32)
        x = x + pos.astype(self.dtype)
        prefix = []
        if cfg.class_token:
            cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, cfg.width), jnp.float32)
            prefix.append(jnp.broadcast_to(cls.astype(self.dtype), (b, 1, cfg.width)))
        if cfg.registers:
            reg = self.param("reg_token", nn.initializers.normal(1e-6), (1, cfg.registers, cfg.width), jnp.float32)
            prefix.append(jnp.broadcast_to(reg.astype(self.dtype), (b, cfg.registers, cfg.width)))
        x = jnp.concatenate(prefix + [x], axis=1)
        if stem_only:
            return x
        feature_index = cfg.feature_block % cfg.depth
        features = None
        if self.use_film and cfg.fused_film and modulations is None:
            modulations = FusedFiLM(cfg.depth, cfg.width, self.dtype, name=FUSED_FILM)(condition)
        if modulations is not None and modulations.shape != (b, cfg.depth, 2, cfg.width):
            raise ValueError(f"ViT: modulations of shape {modulations.shape}, expected [{b}, {cfg.depth}, 2, {cfg.width}]")
        for i in range(cfg.depth):
            modulation = None if modulations is None else modulations[:, i]
            x = ViTBlock(cfg, self.lora, self.use_film, self.dtype, name=f"blocks_{i}")(x, condition, modulation)
            if i == feature_index:
                features = x
        return features[:, cfg.num_prefix_tokens:]
