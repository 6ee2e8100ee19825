"""The robot side of closed-loop control, for W robots (or simulated worlds) stepping together.

Every control step the loop appends the raw state to the proprio history (H frames, oldest first;
an episode's first frame repeated into the slots before it, as the training loader pads an
episode's start), lets the rule-based planner choose each world's prompt, asks for a new chunk
when the chunk broker needs one, and returns the broker's command for this step. Where the chunk
comes from is the caller's: the simulator's rollout calls its policy in-process, the robot
client asks the model host over the socket. numpy only, so the robot computer needs no JAX.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from vla_jax.control import planner
from vla_jax.control.chunking import ChunkBroker, ChunkingConfig

# (proprio history float32 [W, H, 23], prompts [W]) -> decoded raw chunks [W, K, A]
ChunkSource = Callable[[np.ndarray, list[str]], np.ndarray]


class RobotLoop:
    """Proprio history, planner and chunk broker of W worlds.

    prompt None lets the planner choose (pick, then pass once a grasped hand is lifted); a string
    fixes the prompt of every world for the whole episode (the planner still runs, so its phase
    and switch step stay readable).
    """

    def __init__(
        self,
        n_worlds: int,
        chunk: int,
        action_dim: int,
        proprio_history: int,
        chunking: ChunkingConfig = ChunkingConfig(),
        planner_config: planner.PlannerConfig = planner.PlannerConfig(),
        prompt: str | None = None,
    ):
        self.n_worlds = n_worlds
        self.proprio_history = proprio_history
        self.planner_config = planner_config
        self.fixed_prompt = prompt
        self.broker = ChunkBroker(chunking, n_worlds, chunk, action_dim)
        self.reset()

    def reset(self) -> None:
        """Start an episode; the next ``step`` is its step 0."""
        self.history = None
        self.planner_state = planner.initial_state(self.n_worlds)
        self.prompts = self._prompts(planner.prompts(self.planner_config, self.planner_state))
        self.broker.reset()
        self.t = 0

    def _prompts(self, chosen: list[str]) -> list[str]:
        return [self.fixed_prompt] * self.n_worlds if self.fixed_prompt is not None else list(chosen)

    def step(self, state: np.ndarray, ee_height: np.ndarray, grasped: np.ndarray, chunks: ChunkSource) -> np.ndarray:
        """One control step from the raw state [W, 23], the tool-centre height [W] (metres, world
        z) and the grasp flags [W]; ``chunks`` is called only when a chunk is due. Returns the
        command [W, A]."""
        state = np.asarray(state, np.float32).reshape(self.n_worlds, -1)
        if self.t == 0:
            self.history = np.repeat(state[:, None], self.proprio_history, axis=1)  # [W, H, 23]
        else:
            self.history = np.concatenate([self.history[:, 1:], state[:, None]], axis=1)
        self.planner_state, chosen = planner.update(self.planner_config, self.planner_state, ee_height, grasped)
        self.prompts = self._prompts(chosen)
        if self.broker.needs_chunk(self.t):
            self.broker.add_chunk(self.t, chunks(self.history, self.prompts))
        action = self.broker.action(self.t)
        self.t += 1
        return action
