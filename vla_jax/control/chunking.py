"""The action-chunk broker: plays predicted chunks at the control rate.

The policy returns a chunk of K raw actions per query, float32 [W, K, A]. The broker turns the
chunks it has been given into one action per control step, in one of two ways:

- ``open_loop``: play the newest chunk for ``execute_steps`` steps (default: all K), then ask for
  the next one. Cheapest, but the robot is blind between queries.
- ``ensemble``: ACT's temporal ensembling (Zhao et al. 2023, "Learning Fine-Grained Bimanual
  Manipulation with Low-Cost Hardware", sec. 3.3; the paper names it as its latency fix). A new
  chunk is asked for every ``query_every`` steps; the action at step t is the weighted mean of
  every stored chunk's prediction for step t,

      a_t = sum_i w_i * chunk_i[t - t_i] / sum_i w_i,   w_i = exp(-m * i),

  where the predictions are ordered **oldest first, i = 0 the oldest** (ACT's convention, so with
  m > 0 older predictions weigh more, which smooths the motion; m = ensemble_decay, ACT uses 0.01).
  A chunk issued at t_i covers steps t_i .. t_i + K - 1, so at most ceil(K / query_every) chunks
  overlap.

For raw robot actions ``[pos(3), quat(4), joints(16)]`` a weighted mean of unit quaternions is not
a unit quaternion, and q and -q are the same rotation: the quaternion slice is sign-aligned to the
oldest prediction, averaged, and renormalised (a good approximation of the rotation mean when
the predictions are close, which overlapping chunks of one policy are). Positions and joints
are averaged as they are.

numpy only: the robot-side client imports this module. Batched over W worlds that step in
lockstep (the closed-loop evaluation); one robot is W = 1.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from vla_jax.rig import QUATERNION

MODES = ("open_loop", "ensemble")


@dataclasses.dataclass(frozen=True)
class ChunkingConfig:
    """How chunks are played.

    execute_steps: open loop, steps of each chunk played before the next query; 0 = the whole chunk.
    query_every: ensemble, steps between queries (1 = every control step, as in ACT).
    ensemble_decay: m in w_i = exp(-m * i), i = 0 the oldest prediction.
    """

    mode: str = "open_loop"
    execute_steps: int = 0
    query_every: int = 1
    ensemble_decay: float = 0.01

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"ChunkingConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.execute_steps < 0:
            raise ValueError(f"ChunkingConfig.execute_steps must be >= 0 (0 = whole chunk), got {self.execute_steps}")
        if self.query_every < 1:
            raise ValueError(f"ChunkingConfig.query_every must be >= 1, got {self.query_every}")
        if not np.isfinite(self.ensemble_decay):
            raise ValueError(f"ChunkingConfig.ensemble_decay must be finite, got {self.ensemble_decay}")


def ensemble_weights(n_predictions: int, decay: float) -> np.ndarray:
    """Normalised ACT weights for n overlapping predictions, oldest first: exp(-m * i) / sum."""
    weights = np.exp(-decay * np.arange(n_predictions, dtype=np.float64))
    return weights / weights.sum()


def _average_quaternions(quats: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean of unit quaternions [C, W, 4] -> [W, 4], sign-aligned to quats[0]."""
    signs = np.where(np.sum(quats * quats[:1], axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    mean = np.einsum("c,cwq->wq", weights, quats * signs)
    return mean / np.linalg.norm(mean, axis=-1, keepdims=True)


class ChunkBroker:
    """Holds the recent chunks of W worlds and yields one action per control step.

    Use: ``if broker.needs_chunk(t): broker.add_chunk(t, policy(obs))`` then
    ``action = broker.action(t)``, with t the control step counted from the episode's start.
    """

    def __init__(
        self,
        config: ChunkingConfig,
        n_worlds: int,
        chunk_size: int,
        action_dim: int,
        quat_slice: slice | None = QUATERNION,
    ):
        if n_worlds < 1 or chunk_size < 1 or action_dim < 1:
            raise ValueError(
                f"ChunkBroker: n_worlds, chunk_size and action_dim must be >= 1, "
                f"got {n_worlds}, {chunk_size}, {action_dim}"
            )
        self.period = (config.execute_steps or chunk_size) if config.mode == "open_loop" else config.query_every
        if self.period > chunk_size:
            raise ValueError(
                f"ChunkBroker: a chunk of {chunk_size} steps cannot cover {self.period} steps between "
                f"queries ({config.mode}); lower execute_steps/query_every"
            )
        if quat_slice is not None and quat_slice.stop > action_dim:
            raise ValueError(f"ChunkBroker: quat_slice {quat_slice} lies outside action_dim {action_dim}")
        self.config = config
        self.n_worlds = n_worlds
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.quat_slice = quat_slice
        # (issue step, chunk [W, K, A]), oldest first; only chunks that can still cover a step.
        self._chunks: collections.deque[tuple[int, np.ndarray]] = collections.deque()

    def reset(self) -> None:
        """Forget all chunks (a new episode)."""
        self._chunks.clear()

    def needs_chunk(self, t: int) -> bool:
        """Whether a new chunk should be requested at step t."""
        return not self._chunks or t - self._chunks[-1][0] >= self.period

    def add_chunk(self, t: int, chunk: np.ndarray) -> None:
        """Store a chunk predicted at step t, float [W, K, A]; step t is its first action."""
        chunk = np.asarray(chunk)
        expected = (self.n_worlds, self.chunk_size, self.action_dim)
        if chunk.shape != expected:
            raise ValueError(f"ChunkBroker.add_chunk: chunk must have shape [W, K, A] = {expected}, got {chunk.shape}")
        if not np.all(np.isfinite(chunk)):
            raise ValueError("ChunkBroker.add_chunk: chunk holds NaN or infinite actions")
        if self._chunks and t <= self._chunks[-1][0]:
            raise ValueError(f"ChunkBroker.add_chunk: step {t} is not after the last chunk's step {self._chunks[-1][0]}")
        self._chunks.append((t, chunk.astype(np.float64)))
        while t - self._chunks[0][0] >= self.chunk_size:
            self._chunks.popleft()

    def action(self, t: int) -> np.ndarray:
        """The action for step t, float32 [W, A]."""
        if self.config.mode == "open_loop":
            covering = [self._chunks[-1]] if self._chunks else []
        else:
            covering = list(self._chunks)
        covering = [(t0, chunk) for t0, chunk in covering if 0 <= t - t0 < self.chunk_size]
        if not covering:
            raise RuntimeError(f"ChunkBroker.action: no chunk covers step {t}; call add_chunk when needs_chunk(t)")
        if len(covering) == 1:
            t0, chunk = covering[0]
            return chunk[:, t - t0].astype(np.float32)
        predictions = np.stack([chunk[:, t - t0] for t0, chunk in covering])  # [C, W, A], oldest first
        weights = ensemble_weights(len(covering), self.config.ensemble_decay)
        action = np.einsum("c,cwa->wa", weights, predictions)
        if self.quat_slice is not None:
            action[:, self.quat_slice] = _average_quaternions(predictions[:, :, self.quat_slice], weights)
        return action.astype(np.float32)
