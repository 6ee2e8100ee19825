"""Serving layout: the two ViTs' blocks paired, so that each product runs batched over both encoders.

Array letters: G towers (SigLIP, DINOv2, in `TOWERS` order), B images, T tokens, D width, M MLP width.

At serving shapes a ViT product has ~512 rows (two images of 256 patches), too few to keep an
H100's SMs busy: in a profile of the paper-size call the ViTs' products ran at ~330 TFLOP/s where
the LLM's reach ~770. Here both encoders are zero-padded to common shapes - the wider width
(every head's dims widened alike), the wider MLP, the longer token sequence (the extra tokens
masked out as keys) - so the first `Pairing.shared` blocks run as one stacked block whose every
product is batched over the two towers; the deeper encoder's remaining blocks then run alone.

The padding is exact: zero rows and columns keep the padded activations at zero, the LayerNorm
statistics count each tower's real width, the queries are rescaled so a widened head keeps its
own attention scale, and each tower keeps its own GELU and LayerScale. `pair_vit_params` builds
the layout once from the serving ViT trees (LoRA merged, FiLM fused, MLPs padded: see
`inference.inference_params`); `paired_features` runs it. Parity with the two ViTs run apart is
tested on the CPU (tests/test_paired_vits.py).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from vla_jax.models.activations import gelu
from vla_jax.models.film import FUSED_FILM
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.vit import ViT, ViTConfig

TOWERS = ("siglip", "dino")
# The leaves of one block that are vectors over the width or MLP units; stored flattened [G x n]
# so they travel in `packing`'s one buffer per dtype, and viewed as [G, n] inside the program.
_VECTORS = ("norm1/scale", "norm1/bias", "qkv/bias", "proj/bias", "ls1/gamma",
            "norm2/scale", "norm2/bias", "fc1/bias", "fc2/bias", "ls2/gamma")
_STEM = ("patch_embed", "pos_embed", "cls_token", "reg_token")


@dataclasses.dataclass(frozen=True)
class Pairing:
    """The common shapes of two ViT configs (serving's: `inference.inference_config`), in `TOWERS` order."""

    configs: tuple[ViTConfig, ViTConfig]

    def __post_init__(self):
        a, b = self.configs
        if a.heads != b.heads or a.norm_eps != b.norm_eps or a.attention != b.attention or a.fused_film != b.fused_film:
            raise ValueError("Pairing: the ViTs must share heads, norm_eps, attention and fused_film, got "
                             f"{(a.heads, a.norm_eps, a.attention, a.fused_film)} and "
                             f"{(b.heads, b.norm_eps, b.attention, b.fused_film)}")

    @property
    def width(self) -> int:
        return max(c.width for c in self.configs)

    @property
    def mlp_dim(self) -> int:
        return max(c.mlp_dim for c in self.configs)

    @property
    def tokens(self) -> tuple[int, int]:
        return tuple(c.num_prefix_tokens + c.num_patches for c in self.configs)

    @property
    def blocks(self) -> tuple[int, int]:
        """The blocks each tower runs: up to and including its feature block."""
        return tuple(c.feature_block % c.depth + 1 for c in self.configs)

    @property
    def shared(self) -> int:
        return min(self.blocks)

    @property
    def deeper(self) -> int | None:
        """The tower with blocks left after the shared ones (None if both end together)."""
        s, d = self.blocks
        return None if s == d else int(d > s)


def can_pair(siglip: ViTConfig, dino: ViTConfig) -> bool:
    try:
        Pairing((siglip, dino))
    except ValueError:
        return False
    return True


def _pad_block(block: dict, config: ViTConfig, width: int, mlp_dim: int) -> dict:
    """One block's leaves ("norm1/scale", ...) zero-padded to `width` and `mlp_dim`; LayerScale
    ones where the config has none. Each head's dims are widened alike (qkv's columns, proj's rows)
    and the query columns scaled by sqrt(new head dim / old): attention divides the scores by the
    square root of the head dim."""
    d, heads = config.width, config.heads
    hd, hd_to = d // heads, width // heads

    def end(x, axis, size):
        return jnp.pad(x, [(0, size - x.shape[a] if a == axis else 0) for a in range(x.ndim)])

    def per_head(x, axis, parts):  # axis of parts x heads x hd -> parts x heads x hd_to
        x = x.reshape(x.shape[:axis] + (parts, heads, hd) + x.shape[axis + 1:])
        x = jnp.pad(x, [(0, hd_to - hd if a == axis + 2 else 0) for a in range(x.ndim)])
        return x.reshape(x.shape[:axis] + (parts * heads * hd_to,) + x.shape[axis + 3:])

    q_scale = np.repeat(np.asarray([np.sqrt(hd_to / hd), 1.0, 1.0], np.float32), d)
    out = {key: end(block[key], 0, width) for key in ("norm1/scale", "norm1/bias", "proj/bias", "norm2/scale",
                                                       "norm2/bias", "fc2/bias")}
    for key in ("ls1/gamma", "ls2/gamma"):
        out[key] = end(block[key] if config.layer_scale else jnp.ones((d,), block["proj/bias"].dtype), 0, width)
    dtype = block["qkv/kernel"].dtype
    out["qkv/kernel"] = per_head(end(block["qkv/kernel"], 0, width) * q_scale.astype(dtype), 1, 3)
    out["qkv/bias"] = per_head(block["qkv/bias"] * q_scale.astype(dtype), 0, 3)
    out["proj/kernel"] = end(per_head(block["proj/kernel"], 0, 1), 1, width)
    out["fc1/kernel"] = end(end(block["fc1/kernel"], 0, width), 1, mlp_dim)
    out["fc1/bias"] = end(block["fc1/bias"], 0, mlp_dim)
    out["fc2/kernel"] = end(end(block["fc2/kernel"], 0, mlp_dim), 1, width)
    return out


def _stacked(blocks: list[dict]) -> dict:
    """Towers' padded blocks -> one block, leaves [G, ...]; the vectors flattened (`_VECTORS`)."""
    out = {}
    for key in blocks[0]:
        leaf = jnp.stack([b[key] for b in blocks])
        out[key] = leaf.reshape(-1) if key in _VECTORS else leaf
    return out


def pair_vit_params(trees: Mapping[str, dict], pairing: Pairing) -> dict:
    """The serving ViT trees {"siglip", "dino"} (merged LoRA, no fused FiLM subtree) -> the paired
    tree: each tower's stem ("stems/<tower>"), the shared blocks ("pairs/blocks_i", G = 2) and the
    deeper tower's remaining blocks ("tail/blocks_i", G = 1), all at the common width."""
    flat = {name: {"/".join(k): v for k, v in traverse_util.flatten_dict(trees[name]).items()} for name in TOWERS}
    for name in TOWERS:
        if any(k.startswith(FUSED_FILM + "/") or "/film/" in k for k in flat[name]):
            raise ValueError(f"pair_vit_params: {name}'s tree holds FiLM weights; serving passes the modulations")

    def block(g, i):
        prefix = f"blocks_{i}/"
        leaves = {k.removeprefix(prefix): v for k, v in flat[TOWERS[g]].items() if k.startswith(prefix)}
        return _pad_block(leaves, pairing.configs[g], pairing.width, pairing.mlp_dim)

    out = {"stems": {name: {k: v for k, v in trees[name].items() if k in _STEM} for name in TOWERS},
           "pairs": {f"blocks_{i}": _stacked([block(0, i), block(1, i)]) for i in range(pairing.shared)},
           "tail": {}}
    if pairing.deeper is not None:
        out["tail"] = {f"blocks_{i}": _stacked([block(pairing.deeper, i)])
                       for i in range(pairing.shared, pairing.blocks[pairing.deeper])}
    return out


def _block(x: jax.Array, w: dict, modulation: jax.Array | None, *, configs: tuple[ViTConfig, ...],
           lengths: tuple[int, ...] | None) -> jax.Array:
    """One ViT block (vit.ViTBlock's computation) over G padded towers at once: x [G, B, T, D],
    w's leaves [G, ...] (vectors flattened), modulation [G, B, 2, D] or None."""
    g, b, t, d = x.shape
    heads, eps = configs[0].heads, configs[0].norm_eps
    vec = {k: w[k].reshape(g, 1, 1, -1) for k in _VECTORS}
    count = np.asarray([c.width for c in configs], np.float32).reshape(g, 1, 1, 1)

    def norm(x, name):  # flax's LayerNorm (fast variance) over each tower's real width
        x32 = x.astype(jnp.float32)
        mean = jnp.sum(x32, -1, keepdims=True) / count
        var = jnp.maximum(0.0, jnp.sum(x32 * x32, -1, keepdims=True) / count - mean * mean)
        y = (x32 - mean) * (jax.lax.rsqrt(var + eps) * vec[f"{name}/scale"].astype(jnp.float32))
        return (y + vec[f"{name}/bias"].astype(jnp.float32)).astype(x.dtype)

    def dense(x, name):
        return jnp.einsum("gbtd,gde->gbte", x, w[f"{name}/kernel"]) + vec[f"{name}/bias"]

    qkv = dense(norm(x, "norm1"), "qkv").reshape(g * b, t, 3, heads, d // heads)
    seq = None if lengths is None else jnp.repeat(jnp.asarray(lengths, jnp.int32), b)
    attended = jax.nn.dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], key_value_seq_lengths=seq,
                                            implementation=configs[0].attention)
    x = x + dense(attended.reshape(g, b, t, d), "proj") * vec["ls1/gamma"]
    if modulation is not None:
        x = x * (1 + modulation[:, :, None, 0]) + modulation[:, :, None, 1]
    h = dense(norm(x, "norm2"), "fc1")
    tanh = [c.activation == "gelu_tanh" for c in configs]
    if len(set(tanh)) == 1:
        h = gelu(h, approximate=tanh[0])
    else:
        h = jnp.where(np.asarray(tanh).reshape(g, 1, 1, 1), gelu(h, approximate=True), gelu(h))
    return x + dense(h, "fc2") * vec["ls2/gamma"]


def paired_features(tree: dict, pixels: Mapping[str, jax.Array], modulations: Mapping[str, jax.Array] | None, *,
                    pairing: Pairing, dtype: Any) -> dict[str, jax.Array]:
    """Normalised pixels {"siglip", "dino"} [B, R, R, 3] (+ each ViT's FiLM modulations
    [B, depth, 2, width]) -> each ViT's patch features [B, P, width], as `vit.ViT` computes them.
    Its operations are named under "paired_vits" (benchmarks/trace_summary.py reads the name)."""
    with jax.named_scope("paired_vits"):
        return _paired_features(tree, pixels, modulations, pairing, dtype)


def _paired_features(tree, pixels, modulations, pairing, dtype):
    width, tokens = pairing.width, max(pairing.tokens)
    x = []
    for name, config in zip(TOWERS, pairing.configs):
        stem = ViT(config, LoRAConfig(rank=0), dtype=dtype).apply({"params": tree["stems"][name]}, pixels[name], stem_only=True)
        x.append(jnp.pad(stem, ((0, 0), (0, tokens - stem.shape[1]), (0, width - config.width))))
    x = jnp.stack(x)
    mods = None
    if modulations is not None:
        mods = jnp.stack([jnp.pad(modulations[name][:, :pairing.shared].astype(dtype),
                                  ((0, 0), (0, 0), (0, 0), (0, width - c.width)))
                          for name, c in zip(TOWERS, pairing.configs)], axis=0)  # [G, B, shared, 2, D]
    lengths = None if len(set(pairing.tokens)) == 1 else pairing.tokens
    for i in range(pairing.shared):
        x = _block(x, tree["pairs"][f"blocks_{i}"], None if mods is None else mods[:, :, i],
                   configs=pairing.configs, lengths=lengths)
    features = [x[0], x[1]]
    if pairing.deeper is not None:
        g = pairing.deeper
        config = pairing.configs[g]
        y = x[g:g + 1, :, :pairing.tokens[g]]
        for i in range(pairing.shared, pairing.blocks[g]):
            m = None if modulations is None else jnp.pad(
                modulations[TOWERS[g]][None, :, i].astype(dtype), ((0, 0), (0, 0), (0, 0), (0, width - config.width)))
            y = _block(y, tree["tail"][f"blocks_{i}"], m, configs=(config,), lengths=None)
        features[g] = y[0]
    return {name: f[:, c.num_prefix_tokens:c.num_prefix_tokens + c.num_patches, :c.width]
            for name, f, c in zip(TOWERS, features, pairing.configs)}
