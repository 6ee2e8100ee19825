"""FiLM: the prompt modulates every ViT block (the paper's "FiLM Conditioning", after OpenVLA-OFT).

Array letters: B batch (times images inside the ViT), T tokens, D width, C conditioning width.

Between the attention and MLP sub-blocks of each ViT block, `x <- x * (1 + gamma) + beta` with
`gamma`, `beta` linear in the prompt's mean token embedding. OFT averages over the padded prompt;
we average over real tokens only, so the conditioning does not depend on how much padding a batch
happened to need. The projections are zero-initialised: a fresh FiLM is the identity.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import traverse_util

# Where `fuse_film` puts a ViT's fused modulation (`FusedFiLM`'s parameters): the ViT's own "film" subtree.
FUSED_FILM = "film"


def prompt_condition(embeddings: jax.Array, mask: jax.Array) -> jax.Array:
    """[B, L, C] embeddings, [B, L] mask -> [B, C] mean of the real tokens (zero if none)."""
    weights = mask.astype(jnp.float32)[..., None]
    total = jnp.sum(embeddings.astype(jnp.float32) * weights, axis=1)
    return total / jnp.maximum(jnp.sum(weights, axis=1), 1.0)


class FiLM(nn.Module):
    """One block's modulation: a condition [B, C] -> gamma, beta [B, D], computed in `dtype`."""

    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, condition: jax.Array) -> tuple[jax.Array, jax.Array]:
        gamma = nn.Dense(self.width, kernel_init=nn.initializers.zeros, dtype=self.dtype, name="gamma")(condition)
        beta = nn.Dense(self.width, kernel_init=nn.initializers.zeros, dtype=self.dtype, name="beta")(condition)
        return gamma, beta


def modulate(x: jax.Array, gamma: jax.Array, beta: jax.Array) -> jax.Array:
    """x [B, T, D] * (1 + gamma) + beta, gamma and beta [B, D]."""
    return x * (1 + gamma.astype(x.dtype)[:, None, :]) + beta.astype(x.dtype)[:, None, :]


class FusedFiLM(nn.Module):
    """Every block's modulation in one product: a condition [B, C] -> [B, depth, 2, D] (gamma,
    beta), the serving layout `fuse_film` builds (one matrix product and two argument buffers
    instead of 2 x depth of each). Its parameters are an nn.Dense's (`kernel` [C, depth x 2 x D],
    `bias`); a ViT holds it as its `film` submodule, and serving runs it on its own, once per
    prompt (`vla_jax.inference.predict`)."""

    depth: int
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, condition: jax.Array) -> jax.Array:
        features = self.depth * 2 * self.width
        kernel = self.param("kernel", nn.initializers.zeros, (condition.shape[-1], features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        out = jnp.dot(condition.astype(self.dtype), kernel.astype(self.dtype)) + bias.astype(self.dtype)
        return out.reshape(condition.shape[0], self.depth, 2, self.width)


def fuse_film(vit_params: dict) -> dict:
    """A ViT tree's per-block FiLM (`blocks_i/film/{gamma,beta}`) as one product (`film`:
    kernel [C, depth x 2 x D], block-major, gamma before beta); other leaves untouched. A tree
    without FiLM comes back unchanged."""
    flat = traverse_util.flatten_dict(vit_params)
    film = {k: v for k, v in flat.items() if len(k) == 4 and k[1] == "film"}
    if not film:
        return vit_params
    depth = 1 + max(int(k[0].removeprefix("blocks_")) for k in film)
    rest = {k: v for k, v in flat.items() if k not in film}
    for leaf in ("kernel", "bias"):
        parts = [film[(f"blocks_{i}", "film", part, leaf)] for i in range(depth) for part in ("gamma", "beta")]
        rest[(FUSED_FILM, leaf)] = jnp.concatenate(parts, axis=-1)
    return traverse_util.unflatten_dict(rest)
