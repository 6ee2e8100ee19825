"""The policy server on loopback: protocol round trips, bad input, disconnects and load.

A small deterministic numpy policy stands in for the model, so every reply can be checked
against the value computed here. Every socket is on 127.0.0.1 with short timeouts.
"""

import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from vla_jax.control import planner
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.serve import protocol
from vla_jax.serve.client import PolicyClient, RobotInterface, ServerError
from vla_jax.serve.policy import run_policy
from vla_jax.serve.server import PolicyServer, ServerLimits, ServerThread

CAMERAS = ("hand_left", "hand_right", "front", "top")
R, H, K, A = 8, 2, 4, 23


class EchoPolicy:
    """actions[w, k] = proprio[w, -1] + (k + 1) * mean(front image) / 255 + 0.001 * len(prompt).

    Prompt "raise" makes the model raise; "sleep:S" makes it take S seconds; "untokenizable" is
    rejected by preprocessing as invalid input.
    """

    spec = protocol.PolicySpec(
        cameras=CAMERAS, image_size=R, proprio_history=H, action_chunk=K, action_dim=A,
        prompts=(planner.PICK_PROMPT, planner.PASS_PROMPT), model_size="echo", n_params=0,
    )

    def preprocess(self, observations):
        if "untokenizable" in observations["prompt"]:
            raise protocol.ProtocolError(protocol.ERROR_BAD_OBSERVATION, "prompt has 99 tokens; the model takes at most 32")
        brightness = observations["images"]["front"].reshape(len(observations["prompt"]), -1).mean(-1) / 255.0
        return observations["proprio"][:, -1], brightness, observations["prompt"]

    def model(self, inputs):
        last, brightness, prompts = inputs
        for prompt in prompts:
            if prompt == "raise":
                raise ValueError("the model refuses this prompt")
            if prompt.startswith("sleep:"):
                time.sleep(float(prompt.split(":")[1]))
        steps = np.arange(1, K + 1)[None, :, None]
        lengths = np.array([len(p) for p in prompts])[:, None, None]
        return last[:, None, :] + steps * brightness[:, None, None] + 0.001 * lengths

    def decode(self, outputs, observations):
        return outputs.astype(np.float32)


LIMITS = ServerLimits(max_message_bytes=2**20, max_prompt_chars=64, max_clients=4, max_worlds=3,
                      idle_timeout_s=5.0, inference_timeout_s=1.0, open_timeout_s=2.0)


@pytest.fixture(scope="module")
def server():
    with ServerThread(PolicyServer(EchoPolicy(), LIMITS, port=0)) as running:
        yield running


def observation(n_worlds=1, seed=0, prompt=planner.PICK_PROMPT, size=R):
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (n_worlds, size, size + 1, 3), dtype=np.uint8) for c in CAMERAS}
    proprio = rng.normal(size=(n_worlds, H, A)).astype(np.float32)
    return {"images": images, "proprio": proprio, "prompt": prompt}


def expected_actions(obs):
    prompts = [obs["prompt"]] * obs["proprio"].shape[0] if isinstance(obs["prompt"], str) else obs["prompt"]
    return run_policy(EchoPolicy(), {**obs, "prompt": prompts})


def test_array_encoding_round_trips_and_rejects_pickle_like_input():
    arrays = {"u8": np.arange(6, dtype=np.uint8).reshape(2, 3), "f32": np.float32([[1.5, -2.0]]),
              "bool": np.array([True, False]), "empty": np.zeros((0, 4), np.float64)}
    decoded = protocol.unpack(protocol.pack({"a": arrays}))["a"]
    for name, array in arrays.items():
        assert decoded[name].dtype == array.dtype and decoded[name].shape == array.shape
        np.testing.assert_array_equal(decoded[name], array)
    with pytest.raises(TypeError, match="dtype"):
        protocol.pack({"x": np.array(["a"], dtype=object)})
    with pytest.raises(TypeError, match="cannot encode"):
        protocol.pack({"x": object()})


def test_health_and_metadata(server):
    with PolicyClient(server.uri, timeout_s=5) as client:
        health = client.health()
        assert health["status"] == "ok" and health["uptime_s"] >= 0
        assert client.metadata() == EchoPolicy.spec
        raw = client.request({"type": "metadata"})
        assert raw["limits"]["max_prompt_chars"] == 64 and raw["action_chunk"] == K


def test_infer_returns_the_policy_chunk_and_timing(server):
    obs = observation(n_worlds=3, seed=1, prompt=["a", "bb", "ccc"])
    with PolicyClient(server.uri, timeout_s=5) as client:
        result = client.infer(**obs)
    assert result.actions.dtype == np.float32 and result.actions.shape == (3, K, A)
    np.testing.assert_array_equal(result.actions, expected_actions(obs))
    timing = result.timing
    for key in ("receive_ms", "queue_ms", "preprocess_ms", "model_ms", "decode_ms", "server_ms", "network_ms"):
        assert timing[key] >= 0.0, key
    stages = sum(timing[k] for k in ("receive_ms", "queue_ms", "preprocess_ms", "model_ms", "decode_ms"))
    assert stages <= timing["server_ms"] + 1e-3 <= timing["roundtrip_ms"] + 1e-3


def _encoded(obs):
    return {"type": "infer", "id": 7, "observation": obs}


def _with(obs, **changes):
    return {**obs, **changes}


def _images_with(obs, camera, value):
    images = dict(obs["images"])
    if value is None:
        del images[camera]
    else:
        images[camera] = value
    return _with(obs, images=images)


GOOD = observation()
BAD_PROPRIO_NAN = GOOD["proprio"].copy()
BAD_PROPRIO_NAN[0, 1, 5] = np.nan
BAD_PROPRIO_INF = GOOD["proprio"].copy()
BAD_PROPRIO_INF[0, 0, 0] = -np.inf
BROKEN_ARRAY = {protocol.ARRAY_TAG: 1, "dtype": "float32", "shape": [1, H, A], "data": b"\x00" * 12}
OBJECT_ARRAY = {protocol.ARRAY_TAG: 1, "dtype": "object", "shape": [1], "data": b"\x80\x04N."}

BAD_REQUESTS = {
    "malformed msgpack": (b"\xc1\x00\x01", protocol.ERROR_MALFORMED, "not valid msgpack"),
    "truncated msgpack": (protocol.pack(_encoded(GOOD))[:-10], protocol.ERROR_MALFORMED, "not valid msgpack"),
    "deeply nested msgpack": (b"\x91" * 5000 + b"\xc0", protocol.ERROR_MALFORMED, "StackError"),
    "not a map": (msgpack.packb([1, 2, 3]), protocol.ERROR_MALFORMED, "must be a msgpack map"),
    "text frame": ("hello", protocol.ERROR_MALFORMED, "text frame"),
    "unknown type": ({"type": "teleport"}, protocol.ERROR_BAD_REQUEST, "'type' must be one of"),
    "missing observation": ({"type": "infer", "id": 7}, protocol.ERROR_BAD_REQUEST, "missing key(s) ['observation']"),
    "missing id": ({"type": "infer", "observation": GOOD}, protocol.ERROR_BAD_REQUEST, "missing key(s) ['id']"),
    "missing proprio": (_encoded({"images": GOOD["images"], "prompt": "x"}), protocol.ERROR_BAD_REQUEST, "['proprio']"),
    "unexpected key": (_encoded(_with(GOOD, depth=1)), protocol.ERROR_BAD_REQUEST, "unexpected key(s) ['depth']"),
    "missing camera": (_encoded(_images_with(GOOD, "top", None)), protocol.ERROR_BAD_OBSERVATION, "missing ['top']"),
    "unknown camera": (_encoded(_images_with(GOOD, "wrist", GOOD["images"]["top"])), protocol.ERROR_BAD_OBSERVATION, "unknown ['wrist']"),
    "image with 4 channels": (_encoded(_images_with(GOOD, "front", np.zeros((1, R, R, 4), np.uint8))),
                              protocol.ERROR_BAD_OBSERVATION, f"'images.front' must be uint8 [1, height, width, 3], got uint8 [1, {R}, {R}, 4]"),
    "image of another world count": (_encoded(_images_with(GOOD, "top", np.zeros((2, R, R, 3), np.uint8))),
                                     protocol.ERROR_BAD_OBSERVATION, f"got uint8 [2, {R}, {R}, 3]"),
    "image without a batch axis": (_encoded(_images_with(GOOD, "top", np.zeros((R, R, 3), np.uint8))),
                                   protocol.ERROR_BAD_OBSERVATION, f"got uint8 [{R}, {R}, 3]"),
    "image wrong dtype": (_encoded(_images_with(GOOD, "hand_left", np.zeros((1, R, R, 3), np.float32))),
                          protocol.ERROR_BAD_OBSERVATION, "'images.hand_left' must be uint8"),
    "image not an array": (_encoded(_images_with(GOOD, "top", [1, 2])), protocol.ERROR_BAD_OBSERVATION, "got list"),
    "proprio NaN": (_encoded(_with(GOOD, proprio=BAD_PROPRIO_NAN)), protocol.ERROR_BAD_OBSERVATION, "NaN or infinite"),
    "proprio infinite": (_encoded(_with(GOOD, proprio=BAD_PROPRIO_INF)), protocol.ERROR_BAD_OBSERVATION, "NaN or infinite"),
    "proprio wrong shape": (_encoded(_with(GOOD, proprio=np.zeros((1, H + 1, A), np.float32))),
                            protocol.ERROR_BAD_OBSERVATION, f"'proprio' must be float32 [W, {H}, {A}]"),
    "proprio float64": (_encoded(_with(GOOD, proprio=GOOD["proprio"].astype(np.float64))), protocol.ERROR_BAD_OBSERVATION, "got float64"),
    "too many worlds": (_encoded(observation(n_worlds=4)), protocol.ERROR_BAD_OBSERVATION, "the server takes 1 to 3"),
    "over-long prompt": (_encoded(_with(GOOD, prompt="x" * 65)), protocol.ERROR_BAD_OBSERVATION, "1 to 64 characters, got 65"),
    "empty prompt": (_encoded(_with(GOOD, prompt="")), protocol.ERROR_BAD_OBSERVATION, "got 0"),
    "prompt list wrong length": (_encoded(_with(GOOD, prompt=["a", "b"])), protocol.ERROR_BAD_OBSERVATION, "list of 1 strings"),
    "array byte count lies": (_encoded(_with(GOOD, proprio=BROKEN_ARRAY)), protocol.ERROR_MALFORMED, "needs 184 bytes, got 12"),
    "array dtype not whitelisted": (_encoded(_with(GOOD, proprio=OBJECT_ARRAY)), protocol.ERROR_MALFORMED, "'object' is not one of"),
}


@pytest.mark.parametrize("name", list(BAD_REQUESTS))
def test_bad_request_gets_an_error_naming_the_problem_and_the_connection_keeps_serving(server, name):
    payload, code, fragment = BAD_REQUESTS[name]
    data = payload if isinstance(payload, (bytes, str)) else protocol.pack(payload)
    with connect(server.uri, open_timeout=2, close_timeout=1) as ws:
        ws.send(data)
        reply = protocol.unpack(ws.recv(timeout=5))
        assert reply["type"] == "error" and reply["error"] == code, reply
        assert fragment in reply["message"], reply["message"]
        ws.send(protocol.pack(_encoded(GOOD)))
        good = protocol.unpack(ws.recv(timeout=5))
        np.testing.assert_array_equal(good["actions"], expected_actions(GOOD))


def test_policy_failure_and_timeout_are_reported_and_serving_goes_on(server):
    with PolicyClient(server.uri, timeout_s=5) as client:
        with pytest.raises(ServerError, match="internal_error: policy failed: ValueError: the model refuses"):
            client.infer(**_with(GOOD, prompt="raise"))
        with pytest.raises(ServerError, match="timeout: inference took longer than 1.0 s"):
            client.infer(**_with(GOOD, prompt="sleep:1.3"))
        with pytest.raises(ServerError, match="bad_observation: prompt has 99 tokens"):
            client.infer(**_with(GOOD, prompt="untokenizable"))
        np.testing.assert_array_equal(client.infer(**GOOD).actions, expected_actions(GOOD))


def test_oversized_message_closes_that_connection_only(server):
    big = _with(GOOD, prompt="x")
    big["images"] = {c: np.zeros((1, 600, 600, 3), np.uint8) for c in CAMERAS}  # ~4.3 MB > 1 MiB limit
    with PolicyClient(server.uri, timeout_s=5) as bystander, PolicyClient(server.uri, timeout_s=5) as sender:
        with pytest.raises(ServerError) as raised:
            sender.infer(**big)
        assert raised.value.code == "message_too_big" and "exceeds limit of 1048576 bytes" in raised.value.message
        np.testing.assert_array_equal(bystander.infer(**GOOD).actions, expected_actions(GOOD))


def _wait_for(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def test_client_that_disconnects_mid_request_does_not_disturb_the_server(server):
    with connect(server.uri, open_timeout=2, close_timeout=1) as ws:
        ws.send(protocol.pack(_encoded(_with(GOOD, prompt="sleep:0.3"))))
    # the server is still computing that reply when the socket goes away.
    with PolicyClient(server.uri, timeout_s=5) as client:
        np.testing.assert_array_equal(client.infer(**GOOD).actions, expected_actions(GOOD))
    _wait_for(lambda: server.server.clients == 0)


def test_many_clients_at_once_each_get_their_own_answers_and_extra_clients_are_refused(server):
    _wait_for(lambda: server.server.clients == 0)
    results, errors = {}, []

    def robot(index):
        try:
            with PolicyClient(server.uri, timeout_s=10) as client:
                for step in range(5):
                    obs = observation(n_worlds=1 + index % 3, seed=100 * index + step, prompt="p" * (index + 1))
                    results[index, step] = (client.infer(**obs).actions, expected_actions(obs))
        except Exception as exc:  # surfaced below; a thread cannot fail the test itself
            errors.append(exc)

    holders = [PolicyClient(server.uri, timeout_s=5) for _ in range(LIMITS.max_clients)]
    try:
        _wait_for(lambda: server.server.clients == LIMITS.max_clients)
        with pytest.raises(ServerError, match="server busy: 4 clients connected, limit 4"):
            PolicyClient(server.uri, timeout_s=5).health()
    finally:
        for holder in holders:
            holder.close()
    _wait_for(lambda: server.server.clients == 0)
    threads = [threading.Thread(target=robot, args=(i,)) for i in range(LIMITS.max_clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    assert not errors, errors
    assert len(results) == 5 * LIMITS.max_clients
    for got, want in results.values():
        np.testing.assert_array_equal(got, want)


def test_idle_connections_are_closed_after_the_timeout():
    limits = ServerLimits(idle_timeout_s=0.3, open_timeout_s=2.0)
    with ServerThread(PolicyServer(EchoPolicy(), limits, port=0)) as running:
        with PolicyClient(running.uri, timeout_s=5) as client:
            client.health()
            time.sleep(0.6)
            with pytest.raises(ServerError, match="idle for 0.3 s"):
                client.health()


def test_robot_interface_plays_chunks_and_switches_prompt_with_the_planner(server):
    config = planner.PlannerConfig(lift_height=0.2)
    with PolicyClient(server.uri, timeout_s=5) as client:
        robot = RobotInterface(client, ChunkingConfig(mode="open_loop", execute_steps=2), config)
        obs = observation()
        heights = [0.1, 0.1, 0.3, 0.3, 0.3]
        for t, height in enumerate(heights):
            state = np.full((1, A), float(t), np.float32)
            action = robot.step(obs["images"], state, height, grasped=True)
            issued = t - t % 2
            # the chunk issued at step `issued` saw the history ending in that step's state and
            # that step's prompt (pick before the lift at t = 2, pass after).
            history = np.stack([np.full(A, max(issued - 1, 0.0)), np.full(A, float(issued))])[None].astype(np.float32)
            prompt = config.pick_prompt if issued < 2 else config.pass_prompt
            want = expected_actions({"images": obs["images"], "proprio": history, "prompt": prompt})[:, t - issued]
            np.testing.assert_array_equal(action, want)
        assert robot.prompts == [config.pass_prompt] and len(robot.timings) == 3


def _concurrently(server, prompts, delay_s=0.15, sizes=None):
    """Client 0 occupies the model with a slow request; the others arrive while it runs."""
    outcomes = {}

    def send(index, prompt):
        if index:
            time.sleep(delay_s)
        obs = observation(n_worlds=1, seed=index, prompt=prompt, size=sizes[index] if sizes else R)
        with PolicyClient(server.uri, timeout_s=5) as client:
            try:
                outcomes[index] = (client.infer(**obs), expected_actions(obs))
            except ServerError as exc:
                outcomes[index] = exc

    threads = [threading.Thread(target=send, args=(i, p)) for i, p in enumerate(prompts)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=10)
    return outcomes


def test_requests_waiting_for_the_model_are_batched_into_one_call(server):
    outcomes = _concurrently(server, ["sleep:0.4", "b", "cc"])
    assert outcomes[0][0].batch_worlds == 1
    for index in (1, 2):
        result, want = outcomes[index]
        np.testing.assert_array_equal(result.actions, want)
        assert result.batch_worlds == 2  # both waited behind the slow call and shared the next one
        assert result.timing["queue_ms"] > 100.0


def test_requests_with_different_image_sizes_are_not_batched_together(server):
    outcomes = _concurrently(server, ["sleep:0.4", "b", "cc"], sizes=[R, R, 2 * R])
    for index in (1, 2):
        result, want = outcomes[index]
        np.testing.assert_array_equal(result.actions, want)
        assert result.batch_worlds == 1


def test_a_request_that_breaks_a_batched_call_fails_alone(server):
    outcomes = _concurrently(server, ["sleep:0.4", "raise", "cc"])
    assert isinstance(outcomes[1], ServerError) and outcomes[1].code == protocol.ERROR_INTERNAL
    result, want = outcomes[2]
    np.testing.assert_array_equal(result.actions, want)
    assert result.batch_worlds == 1  # rerun on its own after the batched call failed
