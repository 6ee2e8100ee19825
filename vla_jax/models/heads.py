"""The parallel-decoding heads: OFT's L1-regression action head and the auxiliary hand head.

Array letters: B batch, K action chunk, A action dim, N images, D LLM width, W head hidden width.

Both heads read the LLM's final hidden states. The action head sees, for each chunk step, the
hidden states of that step's A action tokens concatenated ([B, K, A * D]) and maps them through
OFT's MLP-ResNet (LayerNorm, Dense, ReLU, two residual blocks, LayerNorm, Dense) to [B, K, A].
The hand head (the paper's auxiliary loss) predicts, per camera, the collaborator's 21 2-D
keypoints in normalised image coordinates (a sigmoid keeps them in [0, 1]) from that camera's
mean patch hidden state joined with the mean action hidden state, and the target-cube logits
from the mean action hidden state.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from vla_jax.rig import NUM_KEYPOINTS, NUM_TARGETS


def _norm(x: jax.Array, name: str) -> jax.Array:
    return nn.LayerNorm(dtype=jnp.float32, name=name)(x.astype(jnp.float32)).astype(x.dtype)


class MLPResNet(nn.Module):
    """[..., I] -> [..., O] through `blocks` pre-norm residual ReLU blocks of width `hidden`."""

    hidden: int
    out: int
    blocks: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = jax.nn.relu(nn.Dense(self.hidden, dtype=self.dtype, name="fc_in")(_norm(x, "norm_in")))
        for i in range(self.blocks):
            x = x + jax.nn.relu(nn.Dense(self.hidden, dtype=self.dtype, name=f"block_{i}")(_norm(x, f"norm_{i}")))
        return nn.Dense(self.out, dtype=self.dtype, name="fc_out")(_norm(x, "norm_out"))


class ActionHead(nn.Module):
    """[B, K * A, D] action-token hidden states -> [B, K, A] actions (the codec's normalised space)."""

    chunk: int
    action_dim: int
    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, hidden: jax.Array) -> jax.Array:
        b = hidden.shape[0]
        per_step = hidden.reshape(b, self.chunk, self.action_dim * hidden.shape[-1])
        out = MLPResNet(self.hidden, self.action_dim, dtype=self.dtype, name="mlp")(per_step)
        return out.astype(jnp.float32)


class HandHead(nn.Module):
    """Per-camera patch hidden states [B, N, D] and action hidden states [B, K * A, D] ->
    keypoints [B, N, 21, 2] in [0, 1] and target logits [B, 2]."""

    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, camera_hidden: jax.Array, action_hidden: jax.Array) -> tuple[jax.Array, jax.Array]:
        pooled = jnp.mean(action_hidden.astype(jnp.float32), axis=1).astype(self.dtype)
        b, n, _ = camera_hidden.shape
        joined = jnp.concatenate([camera_hidden, jnp.broadcast_to(pooled[:, None], (b, n, pooled.shape[-1]))], -1)
        keypoint_logits = MLPResNet(self.hidden, NUM_KEYPOINTS * 2, dtype=self.dtype, name="keypoints")(joined)
        keypoints = jax.nn.sigmoid(keypoint_logits.astype(jnp.float32)).reshape(b, n, NUM_KEYPOINTS, 2)
        target_logits = MLPResNet(self.hidden, NUM_TARGETS, dtype=self.dtype, name="target")(pooled)
        return keypoints, target_logits.astype(jnp.float32)
