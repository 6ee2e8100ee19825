"""Projections into the language model's width: the vision projector and the proprio projector.

Array letters: B batch, P patch tokens (all images), F fused vision width, H history, D LLM width.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from vla_jax.models.activations import gelu
from vla_jax.models.lora import Dense, LoRAConfig


class VisionProjector(nn.Module):
    """OpenVLA's fused-backbone projector: F -> 4F -> D -> D with exact GELU between ([B, P, F] -> [B, P, D])."""

    width: int
    lora: LoRAConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        h = Dense(4 * features.shape[-1], self.lora, dtype=self.dtype, name="fc1")(features)
        h = Dense(self.width, self.lora, dtype=self.dtype, name="fc2")(gelu(h))
        return Dense(self.width, self.lora, dtype=self.dtype, name="fc3")(gelu(h))


class ProprioProjector(nn.Module):
    """OFT's proprio projector: the history's features [B, H, F] (`vla_jax.actions.proprio.proprio_features`) flattened -> D -> D with GELU, one token [B, 1, D].

    Trained in full (not through LoRA): it has no pretrained weights.
    """

    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, proprio: jax.Array) -> jax.Array:
        flat = proprio.reshape(proprio.shape[0], -1).astype(self.dtype)
        h = nn.Dense(self.width, dtype=self.dtype, name="fc1")(flat)
        return nn.Dense(self.width, dtype=self.dtype, name="fc2")(gelu(h))[:, None, :]
