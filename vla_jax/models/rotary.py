"""Rotary position embeddings in LLaMA's layout (transformers' `rotate_half`: a head's first half
pairs with its second half), as HF checkpoints store q/k.

Array letters: B batch, T tokens, H heads, E head width.

The tables keep one half of the frequencies ([B, T, E/2]: both halves of a head share them);
`apply_rotary` turns each (first, second) pair by its angle. The fused attention kernel
(`pallas_attention`) applies the same rotation to q and k as it loads them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def rotary_tables(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """[B, T] integer positions -> cos, sin [B, T, E/2] float32."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    return jnp.cos(angles), jnp.sin(angles)


def rotate(first: jax.Array, second: jax.Array, cos: jax.Array, sin: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A head's two halves turned in float32: (first cos - second sin, second cos + first sin)."""
    first, second = first.astype(jnp.float32), second.astype(jnp.float32)
    return first * cos - second * sin, second * cos + first * sin


def apply_rotary(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x [B, T, H, E], tables [B, T, E/2] -> x rotated, in x's dtype."""
    first, second = jnp.split(x, 2, axis=-1)
    turned = rotate(first, second, cos[:, :, None], sin[:, :, None])
    return jnp.concatenate(turned, axis=-1).astype(x.dtype)
