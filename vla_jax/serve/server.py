"""The model host: serves a StagedPolicy over WebSocket, robust to bad input and many clients.

One asyncio event loop owns the sockets; inference runs on a single worker thread, so the model
is used by one request at a time (a JAX policy on one device gains nothing from concurrent calls)
while the loop keeps answering health checks, validating other clients' requests and rejecting
bad ones. Every bad request gets an error reply naming the problem and the connection stays
open; only an oversized message (which cannot be read) or a client over the limit closes it.

Timing in each reply (milliseconds, server side):
  receive_ms    msgpack decode + validation
  queue_ms      waiting for the inference thread (other clients' requests)
  preprocess_ms, model_ms, decode_ms   the policy's stages
  server_ms     from the frame's arrival to the reply being ready (sum of the above + overhead)
The client adds network_ms = its round trip - server_ms (transfer and both sides' encoding).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import threading
import time

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from vla_jax.serve import protocol
from vla_jax.serve.policy import StagedPolicy, run_policy, warmup_observation

log = logging.getLogger("vla_jax.serve")


@dataclasses.dataclass(frozen=True)
class ServerLimits:
    """Configurable limits; the defaults suit one robot (4 cameras at 224 px, a few worlds)."""

    max_message_bytes: int = 16 * 2**20
    max_prompt_chars: int = 256
    max_clients: int = 8
    max_worlds: int = 8
    idle_timeout_s: float = 300.0  # a connection that sends nothing for this long is closed
    inference_timeout_s: float = 30.0  # a request waiting (queue + model) longer gets ERROR_TIMEOUT
    open_timeout_s: float = 10.0  # WebSocket handshake
    ping_interval_s: float = 20.0  # keepalive; a peer that misses a pong for as long is dropped

    def __post_init__(self):
        for field in dataclasses.fields(self):
            if not getattr(self, field.name) > 0:
                raise ValueError(f"ServerLimits.{field.name} must be > 0, got {getattr(self, field.name)}")


def _ms(seconds: float) -> float:
    return round(1e3 * seconds, 3)


class PolicyServer:
    """Serves one policy. ``await server.run(ready)`` warms the policy up, then binds and serves
    until ``stop``; no connection is accepted before the warm-up has finished."""

    def __init__(self, policy: StagedPolicy, limits: ServerLimits = ServerLimits(), host: str = "127.0.0.1", port: int = 8000):
        self.policy = policy
        self.limits = limits
        self.host = host
        self.port = port
        self.started = time.monotonic()
        self.served = 0
        self.clients = 0
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._stop: asyncio.Event | None = None

    def warmup(self, repeats: int = 2) -> float:
        """Compile and run the policy on a dummy observation; returns the last call's seconds."""
        observation = warmup_observation(self.policy.spec)
        for _ in range(repeats):
            start = time.perf_counter()
            run_policy(self.policy, observation)
        return time.perf_counter() - start

    def metadata(self) -> dict:
        limits = dataclasses.asdict(self.limits)
        return {"type": "metadata", "protocol": protocol.PROTOCOL_VERSION, **self.policy.spec.to_message(), "limits": limits}

    async def run(self, ready: threading.Event | None = None) -> None:
        """Warm up, bind (``port=0`` picks a free one, stored back in ``self.port``), serve until ``stop``."""
        self._stop = asyncio.Event()
        warm_s = self.warmup()
        log.info("warmed up: one call takes %.1f ms", 1e3 * warm_s)
        async with serve(
            self._handle,
            self.host,
            self.port,
            max_size=self.limits.max_message_bytes,
            open_timeout=self.limits.open_timeout_s,
            ping_interval=self.limits.ping_interval_s,
            ping_timeout=self.limits.ping_interval_s,
            close_timeout=5.0,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d", self.policy.spec.model_size, self.host, self.port)
            if ready is not None:
                ready.set()
            await self._stop.wait()
        self._executor.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        """Ask a running server to stop (call from the server's event loop)."""
        if self._stop is not None:
            self._stop.set()

    async def _handle(self, connection: ServerConnection) -> None:
        if self.clients >= self.limits.max_clients:
            reason = f"server busy: {self.clients} clients connected, limit {self.limits.max_clients}"
            try:
                await connection.send(protocol.pack(protocol.error_reply(protocol.ERROR_BUSY, reason)))
                await connection.close(protocol.CLOSE_TRY_AGAIN, reason)
            except ConnectionClosed:
                pass
            return
        self.clients += 1
        try:
            while True:
                try:
                    data = await asyncio.wait_for(connection.recv(), self.limits.idle_timeout_s)
                except TimeoutError:
                    await connection.close(1000, f"idle for {self.limits.idle_timeout_s} s")
                    return
                reply = await self._reply(data, time.perf_counter())
                # A client that left mid-request raises ConnectionClosed here; nothing else to do.
                await connection.send(protocol.pack(reply))
        except ConnectionClosed as exc:
            log.info("client %s left: %s", connection.remote_address, exc)
        finally:
            self.clients -= 1

    async def _reply(self, data: bytes | str, arrived: float) -> dict:
        request_id = None
        try:
            message = protocol.unpack(data)
            request_id = message.get("id") if isinstance(message.get("id"), int) else None
            kind, request_id = protocol.parse_request(message)
            if kind == "health":
                return {"type": "health", "status": "ok", "uptime_s": round(time.monotonic() - self.started, 3), "served": self.served}
            if kind == "metadata":
                return self.metadata()
            observation = protocol.validate_observation(
                message["observation"], self.policy.spec, self.limits.max_worlds, self.limits.max_prompt_chars
            )
        except protocol.ProtocolError as exc:
            return protocol.error_reply(exc.code, exc.message, request_id)
        validated = time.perf_counter()
        future = asyncio.get_running_loop().run_in_executor(self._executor, self._infer, observation, validated)
        try:
            actions, timing = await asyncio.wait_for(asyncio.shield(future), self.limits.inference_timeout_s)
        except TimeoutError:
            return protocol.error_reply(
                protocol.ERROR_TIMEOUT, f"inference took longer than {self.limits.inference_timeout_s} s", request_id
            )
        except Exception as exc:  # the policy failed on this input; report it and keep serving
            log.exception("policy failed on request %s", request_id)
            return protocol.error_reply(protocol.ERROR_INTERNAL, f"policy failed: {type(exc).__name__}: {exc}", request_id)
        self.served += 1
        timing = {"receive_ms": _ms(validated - arrived), **timing, "server_ms": _ms(time.perf_counter() - arrived)}
        return {"type": "actions", "id": request_id, "actions": actions, "timing": timing}

    def _infer(self, observation: dict, submitted: float) -> tuple[np.ndarray, dict]:
        start = time.perf_counter()
        inputs = self.policy.preprocess(observation)
        preprocessed = time.perf_counter()
        outputs = self.policy.model(inputs)
        modelled = time.perf_counter()
        actions = np.asarray(self.policy.decode(outputs, observation))
        decoded = time.perf_counter()
        spec = self.policy.spec
        expected = (observation["proprio"].shape[0], spec.action_chunk, spec.action_dim)
        if actions.shape != expected or actions.dtype != np.float32:
            raise RuntimeError(f"policy returned {actions.dtype} {list(actions.shape)}, contract is float32 {list(expected)}")
        if not np.all(np.isfinite(actions)):
            raise RuntimeError("policy returned NaN or infinite actions")
        timing = {
            "queue_ms": _ms(start - submitted),
            "preprocess_ms": _ms(preprocessed - start),
            "model_ms": _ms(modelled - preprocessed),
            "decode_ms": _ms(decoded - modelled),
        }
        return actions, timing


class ServerThread:
    """Runs a PolicyServer on its own event loop in a background thread (tests, the demo).

    ``with ServerThread(server) as running: running.port`` -- started and warmed up on entry,
    stopped and joined on exit.
    """

    def __init__(self, server: PolicyServer, start_timeout_s: float = 30.0):
        self.server = server
        self.start_timeout_s = start_timeout_s
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="policy-server", daemon=True)
        self._error: BaseException | None = None

    def _main(self) -> None:
        try:
            self._loop.run_until_complete(self.server.run(self._ready))
        except BaseException as exc:  # surfaced to the starting thread
            self._error = exc
            self._ready.set()
        finally:
            self._loop.close()

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def uri(self) -> str:
        return f"ws://{self.server.host}:{self.server.port}"

    def __enter__(self) -> "ServerThread":
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s) or self._error is not None:
            raise RuntimeError(f"policy server did not start: {self._error!r}")
        return self

    def __exit__(self, *exc_info) -> None:
        self._loop.call_soon_threadsafe(self.server.stop)
        self._thread.join(timeout=10.0)
