"""The robot interface: talks to the model host and turns its chunks into per-step actions.

Imports numpy, websockets, msgpack and the numpy-only control modules -- never JAX -- so a robot
computer needs nothing else (tests/test_serve_client_nojax.py checks it).

- ``PolicyClient``: one WebSocket connection speaking openpi's protocol (``protocol.py``): the
  metadata the server sends on connect (``metadata()``, ``metadata_message``), ``infer(...)``
  over W worlds at once, and ``health()`` from the server's ``GET /healthz``.
- ``RobotInterface``: the control loop's side of the robot: keeps the proprio history the
  model was trained with, lets the pick-then-pass planner choose the prompt (or takes a fixed
  one), asks for a chunk when the broker needs one and returns one 23-D action per control step.
"""

from __future__ import annotations

import dataclasses
import json
import time
import urllib.parse
import urllib.request

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vla_jax.control import planner
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.control.robot import RobotLoop
from vla_jax.inference.policy import PolicySpec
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
        try:
            self.metadata_message = self._receive()  # the server speaks first
        except ServerError:
            self._connection.close()
            raise

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _receive(self) -> dict:
        """The next binary frame as a map; an error frame or a close raises ServerError."""
        try:
            frame = self._connection.recv(timeout=self.timeout_s)
        except ConnectionClosed as exc:
            close = exc.rcvd
            code = {protocol.CLOSE_TOO_BIG: "message_too_big", protocol.CLOSE_TRY_AGAIN: protocol.ERROR_BUSY}.get(
                close.code if close else None, "connection_closed"
            )
            raise ServerError(code, close.reason if close and close.reason else str(exc)) from None
        if isinstance(frame, str):
            raise ServerError(*protocol.parse_error_text(frame))
        return protocol.unpack(frame)

    def request(self, message: dict) -> dict:
        """Send one observation map and return the reply map; error replies raise ServerError."""
        try:
            self._connection.send(protocol.pack(message))
        except ConnectionClosed:
            pass  # the close frame's code and reason are read by _receive
        return self._receive()

    def health(self) -> dict:
        """The server's ``GET /healthz`` answer: status, uptime_s, served."""
        parts = urllib.parse.urlsplit(self.uri)
        url = urllib.parse.urlunsplit(("https" if parts.scheme == "wss" else "http", parts.netloc, "/healthz", "", ""))
        with urllib.request.urlopen(url, timeout=self.timeout_s) as response:
            return json.loads(response.read())

    def metadata(self) -> PolicySpec:
        return protocol.parse_spec(self.metadata_message)

    def infer(self, images: dict[str, np.ndarray], proprio: np.ndarray, prompt: str | list[str]) -> InferResult:
        """images: camera -> uint8 [W, R, R, 3]; proprio: float32 [W, H, 23] raw states, oldest first."""
        observation = protocol.observation_message(images, np.asarray(proprio, np.float32), prompt)
        start = time.perf_counter()
        reply = self.request(observation)
        roundtrip_ms = 1e3 * (time.perf_counter() - start)
        if not isinstance(reply.get("actions"), np.ndarray):
            raise ServerError("bad_reply", f"expected a map with 'actions', got keys {sorted(reply)}")
        timing = {**reply["server_timing"], "roundtrip_ms": roundtrip_ms,
                  "network_ms": roundtrip_ms - reply["server_timing"]["server_ms"]}
        return InferResult(actions=reply["actions"], timing=timing, batch_worlds=reply["batch_worlds"])


class RobotInterface:
    """Per-step control through the server for W robots (or simulated worlds) stepping together:
    the robot loop (``vla_jax.control.robot.RobotLoop``: proprio history, planner, chunk broker)
    with the server as its source of chunks. ``prompt`` as in RobotLoop."""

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
        self.loop = RobotLoop(n_worlds, self.spec.action_chunk, self.spec.action_dim, self.spec.proprio_history,
                              chunking, planner_config, prompt)
        self.timings: list[dict] = []

    def reset(self) -> None:
        """Start an episode; the next ``step`` is its step 0."""
        self.loop.reset()

    def step(self, images: dict[str, np.ndarray], state: np.ndarray, ee_height, grasped) -> np.ndarray:
        """One control step: images camera -> uint8 [W, R, R, 3] (at least the model's cameras),
        raw state [W, 23], hand height [W] (metres, world z) and grasp flags [W]; returns [W, 23]."""

        def served(history, prompts):
            # the robot may have more cameras than the model reads; send only the model's
            result = self.client.infer({c: images[c] for c in self.spec.cameras}, history, prompts)
            self.timings.append(result.timing)
            return result.actions

        return self.loop.step(state, ee_height, grasped, served)
