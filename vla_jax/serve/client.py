"""The robot interface: talks to the model host and turns its chunks into per-step actions.

Imports numpy, websockets, msgpack and the numpy-only control modules -- never JAX -- so a robot
computer needs nothing else (tests/test_serve_client_nojax.py checks it).

- ``PolicyClient``: one WebSocket connection; ``metadata()``, ``health()``, ``infer(...)``.
- ``RobotInterface``: the control loop's side of the robot: keeps the proprio history the
  model was trained with, lets the pick-then-pass planner choose the prompt (or takes a fixed
  one), asks for a chunk when the broker needs one and returns one 23-D action per control step.
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vla_jax.control import planner
from vla_jax.control.chunking import ChunkBroker, ChunkingConfig
from vla_jax.serve import protocol


class ServerError(RuntimeError):
    """The server rejected a request (``code`` is a protocol ERROR_* constant) or closed the connection."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclasses.dataclass(frozen=True)
class InferResult:
    actions: np.ndarray  # float32 [W, K, 23] decoded raw actions
    timing: dict  # the server's stages (ms) plus "roundtrip_ms" and "network_ms" measured here
    batch_worlds: int  # worlds in the server's policy call that answered (other clients' included)


class PolicyClient:
    """A synchronous connection to a policy server (``with PolicyClient(uri) as client: ...``)."""

    def __init__(self, uri: str = "ws://127.0.0.1:8000", timeout_s: float = 30.0, max_message_bytes: int = 16 * 2**20):
        self.uri = uri
        self.timeout_s = timeout_s
        try:
            self._connection = connect(uri, open_timeout=timeout_s, max_size=max_message_bytes, close_timeout=2.0, legacy=True)
        except OSError as exc:
            raise ConnectionError(f"cannot reach the policy server at {uri}: {exc}") from exc
        self._ids = itertools.count()

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def request(self, message: dict) -> dict:
        """Send one message and return the reply map; error replies raise ServerError."""
        try:
            self._connection.send(protocol.pack(message))
            reply = protocol.unpack(self._connection.recv(timeout=self.timeout_s))
        except ConnectionClosed as exc:
            close = exc.rcvd
            code = {protocol.CLOSE_TOO_BIG: "message_too_big", protocol.CLOSE_TRY_AGAIN: protocol.ERROR_BUSY}.get(
                close.code if close else None, "connection_closed"
            )
            raise ServerError(code, close.reason if close and close.reason else str(exc)) from None
        if reply.get("type") == "error":
            raise ServerError(reply.get("error", "unknown"), reply.get("message", ""))
        return reply

    def health(self) -> dict:
        return self.request({"type": "health"})

    def metadata(self) -> protocol.PolicySpec:
        return protocol.PolicySpec.from_message(self.request({"type": "metadata"}))

    def infer(self, images: dict[str, np.ndarray], proprio: np.ndarray, prompt: str | list[str]) -> InferResult:
        """images: camera -> uint8 [W, R, R, 3]; proprio: float32 [W, H, 23] raw states, oldest first."""
        request_id = next(self._ids)
        observation = {"images": images, "proprio": np.asarray(proprio, np.float32), "prompt": prompt}
        start = time.perf_counter()
        reply = self.request({"type": "infer", "id": request_id, "observation": observation})
        roundtrip_ms = 1e3 * (time.perf_counter() - start)
        if reply.get("type") != "actions" or reply.get("id") != request_id:
            raise ServerError("bad_reply", f"expected actions for request {request_id}, got {reply.get('type')} {reply.get('id')}")
        timing = {**reply["timing"], "roundtrip_ms": roundtrip_ms, "network_ms": roundtrip_ms - reply["timing"]["server_ms"]}
        return InferResult(actions=reply["actions"], timing=timing, batch_worlds=reply["batch_worlds"])


class RobotInterface:
    """Per-step control through the server for W robots (or simulated worlds) stepping together.

    prompt=None lets the planner choose (pick, then pass once a grasped hand is lifted); a string
    fixes the prompt for the whole episode.
    """

    def __init__(
        self,
        client: PolicyClient,
        chunking: ChunkingConfig = ChunkingConfig(),
        planner_config: planner.PlannerConfig = planner.PlannerConfig(),
        prompt: str | None = None,
        n_worlds: int = 1,
    ):
        self.client = client
        self.spec = client.metadata()
        self.planner_config = planner_config
        self.fixed_prompt = prompt
        self.n_worlds = n_worlds
        self.broker = ChunkBroker(chunking, n_worlds, self.spec.action_chunk, self.spec.action_dim)
        self.timings: list[dict] = []
        self.reset()

    def reset(self) -> None:
        """Start an episode; the next ``step`` is its step 0."""
        self.history = np.zeros((self.n_worlds, self.spec.proprio_history, self.spec.action_dim), np.float32)
        self.planner_state = planner.initial_state(self.n_worlds)
        self.prompts = planner.prompts(self.planner_config, self.planner_state)
        self.broker.reset()
        self.t = 0

    def step(self, images: dict[str, np.ndarray], state: np.ndarray, ee_height, grasped) -> np.ndarray:
        """One control step: images camera -> uint8 [W, R, R, 3] (at least the model's cameras),
        raw state [W, 23], hand height [W] (metres, world z) and grasp flags [W]; returns [W, 23]."""
        state = np.asarray(state, np.float32).reshape(self.n_worlds, self.spec.action_dim)
        if self.t == 0:  # the history repeats the first frame, as training pads an episode's start
            self.history = np.repeat(state[:, None], self.spec.proprio_history, axis=1)  # [W, H, 23]
        else:
            self.history = np.concatenate([self.history[:, 1:], state[:, None]], axis=1)
        self.planner_state, self.prompts = planner.update(self.planner_config, self.planner_state, ee_height, grasped)
        if self.broker.needs_chunk(self.t):
            prompt = self.fixed_prompt if self.fixed_prompt is not None else self.prompts
            # the robot may have more cameras than the model reads; send only the model's
            result = self.client.infer({c: images[c] for c in self.spec.cameras}, self.history, prompt)
            self.timings.append(result.timing)
            self.broker.add_chunk(self.t, result.actions)
        action = self.broker.action(self.t)
        self.t += 1
        return action
