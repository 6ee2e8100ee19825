"""The policies closed-loop evaluation compares: the scripted teleoperator (the ceiling), two
trivial baselines (hold still, replay the mean action; the floor) and a trained checkpoint.

Every policy keeps the Policy contract of docs/ARCHITECTURE.md, ``policy(observations) -> float32
[W, K, 23]`` decoded raw chunks, with the observation map the model server also takes:

    {"images": {camera: uint8 [W, R, R, 3]}, "proprio": float32 [W, H, 23] (oldest first),
     "prompt": [W] str, "sim": the env State [W]}

``"sim"`` is privileged simulator state: only the scripted teleoperator reads it (it plays the
human expert, who sees the true target); a trained policy never does. Each policy also says what
the evaluation loop has to prepare: ``cameras`` (rendered only when non-empty, rendering is the
loop's most expensive part), ``proprio_history`` H and ``chunk`` K. ``reset`` starts a batch of
episodes (per-episode randomness, the env it acts in).
"""

from __future__ import annotations

from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.codec import ActionCodec
from vla_jax.actions.normalize import normalize
from vla_jax.inference.policy import StagedPolicy, run_policy
from vla_jax.rig import RAW_DIM
from vla_jax.sim.env import Env, State
from vla_jax.sim.teleop import Teleop


class Policy(Protocol):
    name: str
    chunk: int
    cameras: tuple[str, ...]
    proprio_history: int

    def reset(self, env: Env, rng: jax.Array, state: State) -> None: ...

    def __call__(self, observations: dict) -> np.ndarray: ...


class ScriptedPolicy:
    """The scripted teleoperator that recorded the training data: the ceiling of every table.

    With ``chunk`` K > 1 the chunk is the teleoperator's plan for the next K control steps from
    the current state (its commands at t, t + dt, ...), so an open-loop evaluation of it measures
    what chunking costs an expert. K = 1 replays the expert exactly as it recorded the data.
    """

    cameras: tuple[str, ...] = ()
    proprio_history = 1

    def __init__(self, chunk: int = 1):
        if chunk < 1:
            raise ValueError(f"ScriptedPolicy: chunk must be >= 1, got {chunk}")
        self.chunk = chunk
        self.name = "scripted" if chunk == 1 else f"scripted_k{chunk}"
        self._teleop: Teleop | None = None
        self._params = None

    def reset(self, env: Env, rng: jax.Array, state: State) -> None:
        if self._teleop is None or self._teleop.env is not env:
            self._teleop = Teleop(env)
        self._params = self._teleop.init(rng, state)

    def __call__(self, observations: dict) -> np.ndarray:
        if self._params is None:
            raise RuntimeError("ScriptedPolicy: call reset(env, rng, state) before querying it")
        state = observations["sim"]
        dt = self._teleop.env.control_dt
        steps = []
        for k in range(self.chunk):
            ahead = state.replace(obs={**state.obs, "time": state.obs["time"] + k * dt})
            steps.append(np.asarray(self._teleop(self._params, ahead)))
        return np.stack(steps, axis=1).astype(np.float32)  # [W, K, 23]


class HoldStillPolicy:
    """Commands the current measured state for the whole chunk: the robot never moves."""

    name = "hold_still"
    cameras: tuple[str, ...] = ()
    proprio_history = 1

    def __init__(self, chunk: int = 16):
        self.chunk = chunk

    def reset(self, env: Env, rng: jax.Array, state: State) -> None:
        pass

    def __call__(self, observations: dict) -> np.ndarray:
        current = np.asarray(observations["proprio"][:, -1], np.float32)  # [W, 23]
        return np.repeat(current[:, None], self.chunk, axis=1)


class MeanActionPolicy:
    """Replays the training set's mean compact action relative to the current state at every chunk
    step (the offline evaluation's "mean action" baseline, closed loop): the average motion of the
    dataset with no perception at all."""

    name = "mean_action"
    cameras: tuple[str, ...] = ()
    proprio_history = 1

    def __init__(self, stats: dict, chunk: int = 16, n_components: int = 4, normalization: str = "bounds"):
        self.chunk = chunk
        codec = ActionCodec.from_stats(stats, "compact", n_components, normalization)
        mean = normalize(jnp.asarray(codec.stats.mean), codec.stats, normalization)  # [A]

        def decode(state):  # current states [W, 23] -> raw chunks [W, K, 23]
            return codec.decode(jnp.broadcast_to(mean, (state.shape[0], chunk, codec.dim)), state)

        self._decode = jax.jit(decode)

    def reset(self, env: Env, rng: jax.Array, state: State) -> None:
        pass

    def __call__(self, observations: dict) -> np.ndarray:
        current = jnp.asarray(observations["proprio"][:, -1], jnp.float32)
        return np.asarray(self._decode(current), np.float32)


class TrainedPolicy:
    """A trained model served the way the model host serves it: a ``StagedPolicy`` (e.g.
    ``vla_jax.inference.checkpoint_policy.CheckpointPolicy.load(checkpoint_dir)``), whose stages are the
    training transforms, the network and the checkpoint's action codec and statistics."""

    def __init__(self, staged: StagedPolicy, name: str = "trained"):
        spec = staged.spec
        if spec.action_dim != RAW_DIM:
            raise ValueError(f"TrainedPolicy: the policy must return raw {RAW_DIM}-D actions, its spec says {spec.action_dim}")
        self.staged = staged
        self.name = name
        self.chunk = spec.action_chunk
        self.cameras = tuple(spec.cameras)
        self.proprio_history = spec.proprio_history

    def reset(self, env: Env, rng: jax.Array, state: State) -> None:
        pass

    def __call__(self, observations: dict) -> np.ndarray:
        return run_policy(self.staged, observations)
