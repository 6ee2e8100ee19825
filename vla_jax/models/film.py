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


def prompt_condition(embeddings: jax.Array, mask: jax.Array) -> jax.Array:
    """[B, L, C] embeddings, [B, L] mask -> [B, C] mean of the real tokens (zero if none)."""
    weights = mask.astype(jnp.float32)[..., None]
    total = jnp.sum(embeddings.astype(jnp.float32) * weights, axis=1)
    return total / jnp.maximum(jnp.sum(weights, axis=1), 1.0)


class FiLM(nn.Module):
    """Feature-wise affine modulation of `x` [B, T, D] by a condition [B, C]."""

    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, condition: jax.Array) -> jax.Array:
        width = x.shape[-1]
        gamma = nn.Dense(width, kernel_init=nn.initializers.zeros, name="gamma")(condition)
        beta = nn.Dense(width, kernel_init=nn.initializers.zeros, name="beta")(condition)
        gamma = gamma.astype(self.dtype)[:, None, :]
        beta = beta.astype(self.dtype)[:, None, :]
        return x * (1 + gamma) + beta
