"""The decoder's attention mask, kept in its structured form.

Every mask the LLM runs is one family: causal, except that the sequence's last `tail` positions
(the VLA's action block, OFT parallel decoding) see every key, and keys marked invalid (prompt
padding) are seen by no query. The standalone language model is the family's `tail=0` member.
XLA's and cuDNN's attention take the mask as a dense boolean [B, 1, T, T] (`dense`); the fused
kernel (`pallas_attention`) computes it from positions and skips what no query sees.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AttentionMask:
    """`key_valid` [B, T] bool; `tail` (static) the number of trailing positions that see every key."""

    key_valid: jax.Array
    tail: int = dataclasses.field(default=0, metadata={"static": True})

    def dense(self, queries: int | None = None) -> jax.Array:
        """[B, 1, Q, T] bool (query, key) for the last `queries` positions (None: all T)."""
        t = self.key_valid.shape[1]
        key = jnp.arange(t)
        query = key if queries is None else key[t - queries:]
        sees = (key[None, :] <= query[:, None]) | (query >= t - self.tail)[:, None]
        return (sees[None] & self.key_valid.astype(bool)[:, None, :])[:, None]
