"""The model host: serves a StagedPolicy over WebSocket, robust to bad input and many clients.

It speaks openpi's protocol (`protocol.py`): metadata on connect, then one observation map in and
one `{"actions", "server_timing", "batch_worlds"}` map out per request; `GET /healthz` on the same
port answers 200 with `{"status": "ok", "uptime_s", "served"}` as JSON, as openpi's servers do
(with a plain "OK").

One asyncio event loop owns the sockets; inference runs on a single worker thread, so the model
makes one call at a time (a JAX policy on one device gains nothing from concurrent calls) while
the loop keeps answering health checks, validating other clients' requests and rejecting bad
ones. Requests that wait while the model is busy are batched along the world axis into the next
call, which is where throughput under several clients comes from. Every bad request gets an
error frame naming the problem and the connection stays open; only an oversized message (which
cannot be read) or a client over the limit closes it. Decoding runs on the loop, so it is bounded
first: a frame of more than `max_message_objects` msgpack objects is refused from its headers
before anything is built (`protocol.count_objects`).

A slot is held from connect to close, and pings keep an idle connection open, so idle clients
could hold every slot for `idle_timeout_s`. When all slots are taken, a new client instead takes
the slot of the client longest without a valid request, once that is `evict_idle_s` or more
(error replies do not count: a client cannot keep its slot by sending garbage).

`server_timing` in each reply (milliseconds, server side):
  receive_ms    msgpack decode + validation
  queue_ms      waiting for the inference thread (other clients' requests)
  preprocess_ms, model_ms, decode_ms   the policy's stages (of the whole batched call)
  server_ms     from the frame's arrival to the reply being ready (sum of the above + overhead)
The client adds network_ms = its round trip - server_ms (transfer and both sides' encoding).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import json
import logging
import threading
import time

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from vla_jax.inference.policy import ObservationError, StagedPolicy, run_policy, warmup_observation
from vla_jax.serve import protocol

log = logging.getLogger("vla_jax.serve")
HEALTH_PATH = "/healthz"  # openpi's servers answer health checks here


@dataclasses.dataclass(frozen=True)
class ServerLimits:
    """Configurable limits; the defaults suit one robot (4 cameras at 224 px, a few worlds)."""

    max_message_bytes: int = 16 * 2**20
    max_prompt_chars: int = 256
    max_clients: int = 8
    max_worlds: int = 8  # worlds in one request, and in one batched policy call (a power of two
    # wastes no padding: warm-up compiles the power-of-two batch sizes up to it)
    max_message_objects: int = protocol.MAX_OBJECTS  # msgpack objects in one request, counted before
    # decoding (an observation of 4 cameras and 8 worlds has 80; millions of tiny ones would hold
    # the event loop for seconds); must admit the largest valid observation
    idle_timeout_s: float = 300.0  # a connection that sends nothing for this long is closed
    evict_idle_s: float = 5.0  # when every slot is taken, a client that has had no valid request
    # answered for this long (or since connecting) gives its slot to a new client
    inference_timeout_s: float = 30.0  # a request waiting (queue + model) longer gets ERROR_TIMEOUT
    open_timeout_s: float = 10.0  # WebSocket handshake
    ping_interval_s: float = 20.0  # keepalive; a peer that misses a pong for as long is dropped

    def __post_init__(self):
        for field in dataclasses.fields(self):
            if not getattr(self, field.name) > 0:
                raise ValueError(f"ServerLimits.{field.name} must be > 0, got {getattr(self, field.name)}")


def _ms(seconds: float) -> float:
    return round(1e3 * seconds, 3)


def warmup_batch_sizes(max_worlds: int) -> list[int]:
    """Powers of two up to the first >= max_worlds: the batch shapes a padding policy compiles."""
    sizes = [1]
    while sizes[-1] < max_worlds:
        sizes.append(2 * sizes[-1])
    return sizes


@dataclasses.dataclass
class _Pending:
    observation: dict
    submitted: float
    future: asyncio.Future

    @property
    def n_worlds(self) -> int:
        return self.observation["proprio"].shape[0]

    @property
    def image_sizes(self) -> tuple:
        return tuple(image.shape[1:] for image in self.observation["images"].values())


def _merge(observations: list[dict]) -> dict:
    """Concatenate validated observations along the world axis W."""
    cameras = observations[0]["images"].keys()
    return {
        "images": {c: np.concatenate([o["images"][c] for o in observations]) for c in cameras},
        "proprio": np.concatenate([o["proprio"] for o in observations]),
        "prompt": [p for o in observations for p in o["prompt"]],
    }


class PolicyServer:
    """Serves one policy. ``await server.run(ready)`` warms the policy up, then binds and serves
    until ``stop``; no connection is accepted before the warm-up has finished.

    Requests that arrive while the model is busy are batched into one policy call of at most
    ``limits.max_worlds`` worlds (each reply carries ``batch_worlds``); if a batched call fails,
    its requests are rerun one by one so only the request that broke the policy gets the error.
    """

    def __init__(self, policy: StagedPolicy, limits: ServerLimits = ServerLimits(), host: str = "127.0.0.1", port: int = 8000):
        self.policy = policy
        self.limits = limits
        self.host = host
        self.port = port
        self.started = time.monotonic()
        self.served = 0
        needed = protocol.observation_objects(policy.spec, limits.max_worlds)
        if limits.max_message_objects < needed:
            raise ValueError(f"ServerLimits.max_message_objects is {limits.max_message_objects}; an observation of "
                             f"{limits.max_worlds} worlds of this policy has {needed}")
        # connection -> when it last had a valid request answered (or connected); None while a
        # request is in flight, which makes it no candidate for eviction
        self._idle_since: dict[ServerConnection, float | None] = {}
        self._closing: set[asyncio.Task] = set()  # evictions under way (a task needs a reference)
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._stop: asyncio.Event | None = None
        self._queue: asyncio.Queue[_Pending] | None = None

    def warmup(self, repeats: int = 2) -> float:
        """Compile and run the policy at every warm-up batch size; returns the last call's seconds."""
        for n_worlds in warmup_batch_sizes(self.limits.max_worlds):
            observation = warmup_observation(self.policy.spec, n_worlds)
            for _ in range(repeats):
                start = time.perf_counter()
                run_policy(self.policy, observation)
        return time.perf_counter() - start

    def metadata(self) -> dict:
        """The map sent on connect."""
        limits = dataclasses.asdict(self.limits)
        spec = self.policy.spec
        return {"protocol": protocol.PROTOCOL_VERSION, **spec.to_message(), "observation_spec": protocol.observation_spec(spec),
                "limits": limits}

    @property
    def clients(self) -> int:
        return len(self._idle_since)

    def health(self) -> dict:
        return {"status": "ok", "uptime_s": round(time.monotonic() - self.started, 3), "served": self.served}

    def _health_check(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path != HEALTH_PATH:
            return None  # the WebSocket handshake goes on
        response = connection.respond(http.HTTPStatus.OK, json.dumps(self.health()) + "\n")
        del response.headers["Content-Type"]  # respond() sets text/plain; Headers may hold several
        response.headers["Content-Type"] = "application/json"
        return response

    async def run(self, ready: threading.Event | None = None) -> None:
        """Warm up, bind (``port=0`` picks a free one, stored back in ``self.port``), serve until ``stop``."""
        self._stop = asyncio.Event()
        self._queue = asyncio.Queue()
        warm_s = self.warmup()
        log.info("warmed up: a call of %d worlds takes %.1f ms", warmup_batch_sizes(self.limits.max_worlds)[-1], 1e3 * warm_s)
        batcher = asyncio.create_task(self._batch_loop())
        try:
            async with serve(
                self._handle,
                self.host,
                self.port,
                process_request=self._health_check,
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
        finally:
            batcher.cancel()
            self._executor.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        """Ask a running server to stop (call from the server's event loop)."""
        if self._stop is not None:
            self._stop.set()

    def _evict_idle(self) -> bool:
        """Close the client longest without a valid request if that is evict_idle_s or more; True
        if it was, its slot then being free at once."""
        now = time.monotonic()
        idle = [(since, c) for c, since in self._idle_since.items() if since is not None and now - since >= self.limits.evict_idle_s]
        if not idle:
            return False
        since, victim = min(idle, key=lambda pair: pair[0])
        del self._idle_since[victim]
        log.info("client %s evicted: idle for %.1f s while the server was full", victim.remote_address, now - since)
        # not awaited: a peer that never answers the close would hold up the new client
        task = asyncio.create_task(victim.close(1000, f"idle for {now - since:.1f} s while the server was full"))
        self._closing.add(task)
        task.add_done_callback(self._closing.discard)
        return True

    async def _handle(self, connection: ServerConnection) -> None:
        if self.clients >= self.limits.max_clients and not self._evict_idle():
            reason = f"server busy: {self.clients} clients connected, limit {self.limits.max_clients}"
            try:
                await connection.send(protocol.error_text(protocol.ERROR_BUSY, reason))
                await connection.close(protocol.CLOSE_TRY_AGAIN, reason)
            except ConnectionClosed:
                pass
            return
        self._idle_since[connection] = time.monotonic()
        try:
            await connection.send(protocol.pack(self.metadata()))
            while True:
                try:
                    data = await asyncio.wait_for(connection.recv(), self.limits.idle_timeout_s)
                except TimeoutError:
                    await connection.close(1000, f"idle for {self.limits.idle_timeout_s} s")
                    return
                if connection not in self._idle_since:
                    return  # evicted; the frame arrived as the close went out
                since = self._idle_since[connection]
                self._idle_since[connection] = None
                reply = await self._reply(data, time.perf_counter())
                self._idle_since[connection] = since if isinstance(reply, str) else time.monotonic()
                # A client that left mid-request raises ConnectionClosed here; nothing else to do.
                await connection.send(reply if isinstance(reply, str) else protocol.pack(reply))
        except ConnectionClosed as exc:
            log.info("client %s left: %s", connection.remote_address, exc)
        finally:
            self._idle_since.pop(connection, None)

    async def _reply(self, data: bytes | str, arrived: float) -> dict | str:
        """The actions map, or the text frame of an error."""
        try:
            observation, batched = protocol.validate_observation(
                protocol.unpack(data, self.limits.max_message_objects), self.policy.spec, self.limits.max_worlds, self.limits.max_prompt_chars
            )
        except protocol.ProtocolError as exc:
            return protocol.error_text(exc.code, exc.message)
        validated = time.perf_counter()
        pending = _Pending(observation, validated, asyncio.get_running_loop().create_future())
        self._queue.put_nowait(pending)
        try:
            actions, timing, batch_worlds = await asyncio.wait_for(asyncio.shield(pending.future), self.limits.inference_timeout_s)
        except TimeoutError:
            pending.future.cancel()  # the batcher skips it if it has not started yet
            return protocol.error_text(protocol.ERROR_TIMEOUT, f"inference took longer than {self.limits.inference_timeout_s} s")
        except ObservationError as exc:  # the policy found the input invalid (e.g. a prompt too long in tokens)
            return protocol.error_text(protocol.ERROR_BAD_OBSERVATION, str(exc))
        except Exception as exc:  # the policy failed on this input; report it and keep serving
            log.warning("policy failed: %r", exc)
            return protocol.error_text(protocol.ERROR_INTERNAL, f"policy failed: {type(exc).__name__}: {exc}")
        self.served += 1
        timing = {"receive_ms": _ms(validated - arrived), **timing, "server_ms": _ms(time.perf_counter() - arrived)}
        return {"actions": actions if batched else actions[0], "server_timing": timing, "batch_worlds": batch_worlds}

    async def _batch_loop(self) -> None:
        """Take waiting requests (in arrival order, up to max_worlds worlds, same image sizes) and
        run them as one policy call."""
        carry = None
        while True:
            batch = [carry if carry is not None else await self._queue.get()]
            carry = None
            worlds = batch[0].n_worlds
            while not self._queue.empty():
                pending = self._queue.get_nowait()
                # images of another resolution cannot share the call's arrays
                if worlds + pending.n_worlds > self.limits.max_worlds or pending.image_sizes != batch[0].image_sizes:
                    carry = pending
                    break
                batch.append(pending)
                worlds += pending.n_worlds
            batch = [p for p in batch if not p.future.done()]  # timed out while waiting
            if batch:
                await self._run_batch(batch)

    async def _run_batch(self, batch: list[_Pending]) -> None:
        started = time.perf_counter()
        try:
            actions, timing = await asyncio.get_running_loop().run_in_executor(
                self._executor, self._infer, [p.observation for p in batch]
            )
        except Exception as exc:
            if len(batch) > 1:  # rerun one by one so only the request that broke the policy fails
                for pending in batch:
                    await self._run_batch([pending])
            elif not batch[0].future.done():
                batch[0].future.set_exception(exc)
            return
        worlds = sum(p.n_worlds for p in batch)
        offset = 0
        for pending in batch:
            if not pending.future.done():
                timing_here = {"queue_ms": _ms(started - pending.submitted), **timing}
                pending.future.set_result((actions[offset : offset + pending.n_worlds], timing_here, worlds))
            offset += pending.n_worlds

    def _infer(self, observations: list[dict]) -> tuple[np.ndarray, dict]:
        """Runs on the policy thread: one policy call over the concatenated observations."""
        start = time.perf_counter()
        observation = _merge(observations) if len(observations) > 1 else observations[0]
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
