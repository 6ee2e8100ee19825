"""The policy server on loopback: protocol round trips, bad input, disconnects and load.

A small deterministic numpy policy stands in for the model, so every reply can be checked
against the value computed here. Every socket is on 127.0.0.1 with short timeouts. Every bad
request is sent in both array encodings the server reads: openpi's msgpack_numpy maps (bytes
keys, `dtype.str`) and the same maps with str keys and dtype names.
"""

import dataclasses
import json
import threading
import time
import tracemalloc
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vla_jax.control import planner
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.serve import protocol
from vla_jax.serve.client import PolicyClient, RobotInterface, ServerError
from vla_jax.serve.server import PolicyServer, ServerLimits, ServerThread
from tests.serve_fixtures import CAMERAS, LIMITS, MODEL_SLEEPING, A, EchoPolicy, H, K, R, expected_actions, observation


@pytest.fixture(scope="module")
def server():
    with ServerThread(PolicyServer(EchoPolicy(), LIMITS, port=0)) as running:
        yield running


def test_array_encoding_round_trips_and_rejects_pickle_like_input():
    arrays = {"u8": np.arange(6, dtype=np.uint8).reshape(2, 3), "f32": np.float32([[1.5, -2.0]]),
              "bool": np.array([True, False]), "empty": np.zeros((0, 4), np.float64),
              "big-endian": np.arange(3, dtype=">i4")}
    packed = protocol.pack({"a": arrays})
    raw = msgpack.unpackb(packed, raw=False)["a"]["f32"]  # openpi's layout: bytes keys, dtype.str
    assert raw == {b"__ndarray__": True, b"data": np.float32([[1.5, -2.0]]).tobytes(), b"dtype": "<f4", b"shape": [1, 2]}
    for encoded in (packed, str_keyed({"a": arrays})):
        decoded = protocol.unpack(encoded)["a"]
        for name, array in arrays.items():
            assert decoded[name].dtype == array.dtype.newbyteorder("=") and decoded[name].shape == array.shape
            np.testing.assert_array_equal(decoded[name], array)
    with pytest.raises(TypeError, match="dtype"):
        protocol.pack({"x": np.array(["a"], dtype=object)})
    with pytest.raises(TypeError, match="cannot encode"):
        protocol.pack({"x": object()})


def test_metadata_arrives_on_connect_and_health_over_http(server):
    with PolicyClient(server.uri, timeout_s=5) as client:
        assert client.metadata() == EchoPolicy.spec
        raw = client.metadata_message
        assert raw["limits"]["max_prompt_chars"] == 64 and raw["action_chunk"] == K
        image = {"shape": [R, R, 3], "dtype": "uint8"}
        assert raw["observation_spec"] == {
            "observation/hand_left_image": image, "observation/hand_right_image": image,
            "observation/front_image": image, "observation/top_image": image,
            "observation/state": {"shape": [H, A], "dtype": "float32"}, "prompt": {"shape": [], "dtype": "str"},
        }
        np.testing.assert_array_equal(client.infer(**GOOD).actions, expected_actions(GOOD))
        health = client.health()
        assert health["status"] == "ok" and health["uptime_s"] >= 0 and health["served"] >= 1
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as response:
        assert response.status == 200 and response.headers["Content-Type"] == "application/json"
        assert json.loads(response.read())["status"] == "ok"


def test_an_observation_built_from_the_metadata_alone_is_served_unbatched(server):
    with connect(server.uri, open_timeout=2, close_timeout=1) as ws:
        spec = protocol.unpack(ws.recv(timeout=5))["observation_spec"]
        rng = np.random.default_rng(3)
        obs = {key: "pick" if field["dtype"] == "str" else
               rng.integers(0, 256, field["shape"]).astype(field["dtype"]) if field["dtype"] == "uint8" else
               rng.normal(size=field["shape"]).astype(field["dtype"]) for key, field in spec.items()}
        ws.send(protocol.pack(obs))
        reply = protocol.unpack(ws.recv(timeout=5))
    images = {c: obs[f"observation/{c}_image"][None] for c in CAMERAS}
    want = expected_actions({"images": images, "proprio": obs["observation/state"][None], "prompt": "pick"})
    assert reply["actions"].shape == (K, A) and reply["batch_worlds"] == 1
    np.testing.assert_array_equal(reply["actions"], want[0])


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


def _wire(obs):
    """The wire observation of a test observation (images camera -> [W, h, w, 3])."""
    return protocol.observation_message(obs["images"], obs["proprio"], obs["prompt"])


def _with(wire, **changes):
    return {**wire, **{key.replace("__", "/"): value for key, value in changes.items()}}


def _without(wire, key):
    return {k: v for k, v in wire.items() if k != key}


def _str_keyed_array(value):
    return {"__ndarray__": True, "dtype": value.dtype.name, "shape": list(value.shape),
            "data": np.ascontiguousarray(value, value.dtype.newbyteorder("<")).tobytes()}


def _bytes_keyed(message):
    """Hand-made array maps (str keys) in openpi's form (bytes keys)."""
    if isinstance(message, dict) and protocol.ARRAY_TAG in message:
        return {k.encode(): v for k, v in message.items()}
    return {k: _bytes_keyed(v) for k, v in message.items()} if isinstance(message, dict) else message


def str_keyed(message):
    """The message in the second encoding: array maps with str keys and dtype names."""
    return msgpack.packb(message, default=_str_keyed_array, use_bin_type=True)


def encode(message, encoding):
    return protocol.pack(_bytes_keyed(message)) if encoding == "openpi" else str_keyed(message)


GOOD = observation()
WIRE = _wire(GOOD)
STATE, FRONT = protocol.STATE_KEY, "observation/front_image"
BAD_PROPRIO_NAN = GOOD["proprio"].copy()
BAD_PROPRIO_NAN[0, 1, 5] = np.nan
BAD_PROPRIO_INF = GOOD["proprio"].copy()
BAD_PROPRIO_INF[0, 0, 0] = -np.inf
BROKEN_ARRAY = {protocol.ARRAY_TAG: True, "dtype": "float32", "shape": [1, H, A], "data": b"\x00" * 12}
OBJECT_ARRAY = {protocol.ARRAY_TAG: True, "dtype": "object", "shape": [1], "data": b"\x80\x04N."}
PICKLE_DTYPE_STR = {protocol.ARRAY_TAG: True, "dtype": "|O", "shape": [1], "data": b"\x80\x04N."}
STATE_BYTES = GOOD["proprio"].tobytes()
# openpi's array map with one key spelt as str: b"shape" and "shape" would both be read as shape
MIXED_KEYS = {b"__ndarray__": True, b"data": STATE_BYTES, b"dtype": "<f4", "shape": [1, H, A]}
SAME_FIELD_TWICE = {**MIXED_KEYS, b"shape": [1, H, A]}
INT_KEY_IN_ARRAY = {b"__ndarray__": True, b"data": STATE_BYTES, b"dtype": "<f4", b"shape": [1, H, A], 1: 2}
BOOL_SHAPE = {protocol.ARRAY_TAG: True, "dtype": "float32", "shape": [True, H, A], "data": STATE_BYTES}
HUNDRED_AXES = {protocol.ARRAY_TAG: True, "dtype": "float32", "shape": [1] * 100, "data": b"\x00" * 4}
DEEP_LIST = b"\x91" * 1000 + b"\xc0"  # [[[...[None]...]]], 1000 deep
DEEP_MAP = b"\x81\xa1k" * 1000 + b"\xc0"  # {"k": {"k": ...}}, 1000 deep


def _raw_with(wire, key, value):
    """The openpi encoding of wire with ``key`` set to the msgpack bytes ``value`` (which no encoder
    writes: a Python list 1000 deep is past msgpack's packing limit)."""
    entries = {**wire, key: None}
    assert len(entries) < 16  # one fixmap header
    body = b"".join(protocol.pack(k) + (value if k == key else protocol.pack(_bytes_keyed(v))) for k, v in entries.items())
    return bytes([0x80 | len(entries)]) + body


DEEP_SHAPE = (b"\x84" + b"".join(protocol.pack(v) for v in (b"__ndarray__", True, b"data", b"", b"dtype", "<f4", b"shape"))
              + DEEP_LIST)

BAD_REQUESTS = {
    "malformed msgpack": (b"\xc1\x00\x01", protocol.ERROR_MALFORMED, "not valid msgpack"),
    "truncated msgpack": (protocol.pack(WIRE)[:-10], protocol.ERROR_MALFORMED, "not valid msgpack"),
    "deeply nested msgpack": (b"\x91" * 5000 + b"\xc0", protocol.ERROR_MALFORMED, "msgpack nested deeper than 8"),
    "1000-deep list as the prompt": (_raw_with(WIRE, "prompt", DEEP_LIST), protocol.ERROR_MALFORMED,
                                     "msgpack nested deeper than 8"),
    "1000-deep map under an extra key": (_raw_with(WIRE, "id", DEEP_MAP), protocol.ERROR_MALFORMED,
                                         "msgpack nested deeper than 8"),
    "1000-deep list as an array shape": (_raw_with(WIRE, STATE, DEEP_SHAPE), protocol.ERROR_MALFORMED,
                                         "msgpack nested deeper than 8"),
    "msgpack extension type": (_raw_with(WIRE, "prompt", msgpack.packb(msgpack.ExtType(5, b"x"))), protocol.ERROR_MALFORMED,
                               "msgpack extension types are not part of the protocol"),
    "not a map": (msgpack.packb([1, 2, 3]), protocol.ERROR_MALFORMED, "must be a msgpack map"),
    "integer map keys": (msgpack.packb({1: 2}), protocol.ERROR_MALFORMED, "not valid msgpack"),
    "text frame": ("hello", protocol.ERROR_MALFORMED, "text frame"),
    "our old envelope": ({"type": "infer", "id": 7, "observation": {}}, protocol.ERROR_BAD_REQUEST,
                         "unexpected ['id', 'observation', 'type']"),
    "missing state": (_without(WIRE, STATE), protocol.ERROR_BAD_REQUEST, "missing ['observation/state']"),
    "unexpected key": (_with(WIRE, depth=1), protocol.ERROR_BAD_REQUEST, "unexpected ['depth']"),
    "missing camera": (_without(WIRE, "observation/top_image"), protocol.ERROR_BAD_REQUEST, "missing ['observation/top_image']"),
    "unknown camera": (_with(WIRE, observation__wrist_image=WIRE[FRONT]), protocol.ERROR_BAD_REQUEST,
                       "unexpected ['observation/wrist_image']"),
    "image with 4 channels": (_with(WIRE, observation__front_image=np.zeros((1, R, R, 4), np.uint8)),
                              protocol.ERROR_BAD_OBSERVATION,
                              f"'observation/front_image' must be uint8 [1, height, width, 3], got uint8 [1, {R}, {R}, 4]"),
    "image of another world count": (_with(WIRE, observation__top_image=np.zeros((2, R, R, 3), np.uint8)),
                                     protocol.ERROR_BAD_OBSERVATION, f"got uint8 [2, {R}, {R}, 3]"),
    "image without the batch axis of the state": (_with(WIRE, observation__top_image=np.zeros((R, R, 3), np.uint8)),
                                                  protocol.ERROR_BAD_OBSERVATION, f"got uint8 [{R}, {R}, 3]"),
    "unbatched state, batched image": (_with(WIRE, observation__state=GOOD["proprio"][0]), protocol.ERROR_BAD_OBSERVATION,
                                       f"'observation/hand_left_image' must be uint8 [height, width, 3], got uint8 [1, {R}, {R + 1}, 3]"),
    "image wrong dtype": (_with(WIRE, observation__hand_left_image=np.zeros((1, R, R, 3), np.float32)),
                          protocol.ERROR_BAD_OBSERVATION, "'observation/hand_left_image' must be uint8"),
    "image not an array": (_with(WIRE, observation__top_image=[1, 2]), protocol.ERROR_BAD_OBSERVATION, "got list"),
    "state NaN": (_with(WIRE, observation__state=BAD_PROPRIO_NAN), protocol.ERROR_BAD_OBSERVATION, "NaN or infinite"),
    "state infinite": (_with(WIRE, observation__state=BAD_PROPRIO_INF), protocol.ERROR_BAD_OBSERVATION, "NaN or infinite"),
    "state wrong shape": (_with(WIRE, observation__state=np.zeros((1, H + 1, A), np.float32)),
                          protocol.ERROR_BAD_OBSERVATION, f"'observation/state' must be float32 [{H}, {A}] (one world) or [W, {H}, {A}]"),
    "state float64": (_with(WIRE, observation__state=GOOD["proprio"].astype(np.float64)), protocol.ERROR_BAD_OBSERVATION, "got float64"),
    "state not an array": (_with(WIRE, observation__state="0"), protocol.ERROR_BAD_OBSERVATION, "got str"),
    "too many worlds": (_wire(observation(n_worlds=4)), protocol.ERROR_BAD_OBSERVATION, "the server takes 1 to 3"),
    "over-long prompt": (_with(WIRE, prompt="x" * 65), protocol.ERROR_BAD_OBSERVATION, "1 to 64 characters, got 65"),
    "empty prompt": (_with(WIRE, prompt=""), protocol.ERROR_BAD_OBSERVATION, "got 0"),
    "prompt list wrong length": (_with(WIRE, prompt=["a", "b"]), protocol.ERROR_BAD_OBSERVATION, "list of 1 strings"),
    "prompt not a string": (_with(WIRE, prompt=3), protocol.ERROR_BAD_OBSERVATION, "'prompt' must be a string"),
    "array byte count lies": (_with(WIRE, observation__state=BROKEN_ARRAY), protocol.ERROR_MALFORMED, "needs 184 bytes, got 12"),
    "array dtype not whitelisted": (_with(WIRE, observation__state=OBJECT_ARRAY), protocol.ERROR_MALFORMED, "'object' is not one of"),
    "array dtype.str of objects": (_with(WIRE, observation__state=PICKLE_DTYPE_STR), protocol.ERROR_MALFORMED, "'|O' is not one of"),
    "array map of str and bytes keys": (_with(WIRE, observation__state=MIXED_KEYS), protocol.ERROR_MALFORMED,
                                        "array encoding mixes str and bytes keys: ['shape', b'__ndarray__', b'data', b'dtype']"),
    "array field as str and as bytes": (_with(WIRE, observation__state=SAME_FIELD_TWICE), protocol.ERROR_MALFORMED,
                                        "mixes str and bytes keys: ['shape', b'__ndarray__', b'data', b'dtype', b'shape']"),
    "integer key in an array map": (_with(WIRE, observation__state=INT_KEY_IN_ARRAY), protocol.ERROR_MALFORMED,
                                    "not valid msgpack: ValueError: int is not allowed for map key"),
    "bytes key beside str keys": (_with(WIRE, **{"x": 1}) | {b"prompt": "pick"}, protocol.ERROR_BAD_REQUEST,
                                  "unexpected ['x', b'prompt']"),
    "array as the dtype": (_with(WIRE, observation__state={**BOOL_SHAPE, "shape": [1, H, A], "dtype": [1, 2]}),
                           protocol.ERROR_MALFORMED, "array dtype [1, 2] is not one of"),
    "map as the shape": (_with(WIRE, observation__state={**BOOL_SHAPE, "shape": {"a": 1}}), protocol.ERROR_MALFORMED,
                         "array shape must be a list of non-negative ints, got {'a': 1}"),
    "bools as the shape": (_with(WIRE, observation__state=BOOL_SHAPE), protocol.ERROR_MALFORMED, "got [True, 2, 23]"),
    "array of 100 axes": (_with(WIRE, observation__state=HUNDRED_AXES), protocol.ERROR_MALFORMED,
                          "array has 100 axes; numpy takes at most 64"),
    "empty array whose size overflows": (_with(WIRE, observation__state={**HUNDRED_AXES, "shape": [0, 2**62, 2**62], "data": b""}),
                                         protocol.ERROR_MALFORMED, "cannot be built: array is too big"),
    "map as the state": (_with(WIRE, observation__state={"a": 1}), protocol.ERROR_BAD_OBSERVATION, "got dict"),
    "map as the prompt": (_with(WIRE, prompt={"a": "b"}), protocol.ERROR_BAD_OBSERVATION, "'prompt' must be a string"),
    "list of lists as the prompt": (_with(WIRE, prompt=[["a"]]), protocol.ERROR_BAD_OBSERVATION, "'prompt' must be a string"),
}


@pytest.mark.parametrize("encoding", ["openpi", "str_keys"])
@pytest.mark.parametrize("name", list(BAD_REQUESTS))
def test_bad_request_gets_an_error_naming_the_problem_and_the_connection_keeps_serving(server, name, encoding):
    payload, code, fragment = BAD_REQUESTS[name]
    data = payload if isinstance(payload, (bytes, str)) else encode(payload, encoding)
    with connect(server.uri, open_timeout=2, close_timeout=1) as ws:
        protocol.unpack(ws.recv(timeout=5))  # the metadata
        ws.send(data)
        reply = ws.recv(timeout=5)
        assert isinstance(reply, str), reply  # errors are text frames, as openpi's servers send them
        assert protocol.parse_error_text(reply) == (code, reply[len(code) + 2:]), reply
        assert fragment in reply, reply
        ws.send(encode(WIRE, encoding))
        good = protocol.unpack(ws.recv(timeout=5))
        np.testing.assert_array_equal(good["actions"], expected_actions(GOOD))


SIXTEEN_MILLION_EMPTY_MAPS = b"\xdd" + (16 * 2**20).to_bytes(4, "big") + b"\x80" * (16 * 2**20)


def _tree(depth):
    """Arrays of 8 arrays, ``depth`` levels, None at the leaves: 8**depth objects in few bytes."""
    tree = b"\xc0"
    for _ in range(depth):
        tree = b"\x98" + tree * 8
    return tree


def test_the_object_limit_admits_the_largest_valid_observation_and_nothing_needs_more():
    obs = observation(n_worlds=3, prompt=["a", "b", "c"])
    # the map, its 6 keys, 4 images of 13 objects (array map, 4 keys, 4 values, 4 dims), the state
    # (3 dims: 12) and a list of 3 prompts (4)
    assert protocol.count_objects(protocol.pack(_wire(obs))) == protocol.observation_objects(EchoPolicy.spec, 3) == 75
    assert protocol.count_objects(str_keyed(_wire(obs))) == 75
    PolicyServer(EchoPolicy(), dataclasses.replace(LIMITS, max_message_objects=75))
    with pytest.raises(ValueError, match="max_message_objects is 74; an observation of 3 worlds of this policy has 75"):
        PolicyServer(EchoPolicy(), dataclasses.replace(LIMITS, max_message_objects=74))


@pytest.mark.parametrize("frame", ["16 million empty maps", "2 million leaves of a tree 7 deep"])
def test_frames_of_millions_of_tiny_objects_are_refused_fast_without_building_them(frame):
    data = SIXTEEN_MILLION_EMPTY_MAPS if frame.startswith("16") else _tree(7)
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(protocol.ProtocolError, match="more than 1024 msgpack objects in one message"):
            protocol.unpack(data)
        elapsed = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert elapsed < 0.1, elapsed  # building them takes seconds
    assert peak < 2**20, peak  # and a gigabyte for the maps


def test_a_frame_of_16_million_empty_maps_gets_an_error_in_well_under_a_second_and_the_connection_serves():
    limits = dataclasses.replace(LIMITS, max_message_bytes=32 * 2**20)
    with ServerThread(PolicyServer(EchoPolicy(), limits, port=0)) as running:
        with connect(running.uri, open_timeout=2, close_timeout=1, max_size=None) as ws, \
                PolicyClient(running.uri, timeout_s=5) as bystander:
            protocol.unpack(ws.recv(timeout=5))
            start = time.perf_counter()
            ws.send(SIXTEEN_MILLION_EMPTY_MAPS)
            reply = ws.recv(timeout=5)
            assert time.perf_counter() - start < 1.0  # the transfer included
            assert reply == "malformed_message: more than 1024 msgpack objects in one message"
            np.testing.assert_array_equal(bystander.infer(**GOOD).actions, expected_actions(GOOD))
            ws.send(protocol.pack(WIRE))
            np.testing.assert_array_equal(protocol.unpack(ws.recv(timeout=5))["actions"], expected_actions(GOOD))


LONG = 3_800_000
ECHOED = {
    "a 3.8 MB key": (_with(WIRE, **{"k" * LONG: 1}), "unexpected ['" + "k" * 64 + "'...]"),
    "a 3.8 MB dtype": (_with(WIRE, observation__state={**BOOL_SHAPE, "shape": [1, H, A], "dtype": "f" * LONG}),
                       "array dtype '" + "f" * 64 + "'... is not one of"),
    "a 3.8 MB key in an array map": (_with(WIRE, observation__state={**BOOL_SHAPE, "x" * LONG: 0}),
                                     "got ['__ndarray__', 'data', 'dtype', 'shape', '" + "x" * 64 + "'...]"),
    "400 unexpected keys": (_with(WIRE, **{f"key{i:03d}": i for i in range(400)}),
                            "unexpected ['key000', 'key001', 'key002', 'key003', 'key004', 'key005', 'key006', 'key007', and 392 more]"),
    "a shape of 64 axes of 2**63": (_with(WIRE, observation__state={**BOOL_SHAPE, "shape": [2**63] * 64}),
                                    "array of dtype float32 and shape [9223372036854775808, 9223372036854775808, 922337203685477580... "
                                    f"needs {str(4 * 2 ** (63 * 64))[:61]}... bytes, got 184"),
}


@pytest.mark.parametrize("name", list(ECHOED))
def test_error_replies_quote_only_a_short_prefix_of_what_was_sent(name):
    payload, fragment = ECHOED[name]
    limits = dataclasses.replace(LIMITS, max_message_bytes=32 * 2**20)
    with ServerThread(PolicyServer(EchoPolicy(), limits, port=0)) as running:
        with connect(running.uri, open_timeout=2, close_timeout=1) as ws:
            protocol.unpack(ws.recv(timeout=5))
            ws.send(encode(payload, "openpi"))
            reply = ws.recv(timeout=5)
            assert fragment in reply and len(reply) < 600, reply[:1000]
            ws.send(protocol.pack(WIRE))
            np.testing.assert_array_equal(protocol.unpack(ws.recv(timeout=5))["actions"], expected_actions(GOOD))


def test_error_text_is_cut_to_its_limit():
    text = protocol.error_text(protocol.ERROR_INTERNAL, "policy failed: " + "x" * 5000)
    assert len(text) == protocol.MAX_ERROR_CHARS == 1024 and text.endswith("x...")
    assert protocol.error_text(protocol.ERROR_TIMEOUT, "short") == "timeout: short"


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
        ws.send(protocol.pack(_with(WIRE, prompt="sleep:0.3")))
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
        with pytest.raises(ServerError, match="server busy: 4 clients connected, limit 4") as refused:
            PolicyClient(server.uri, timeout_s=5)  # refused on connect, before any metadata
        assert refused.value.code == protocol.ERROR_BUSY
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
            np.testing.assert_array_equal(client.infer(**GOOD).actions, expected_actions(GOOD))
            time.sleep(0.6)
            with pytest.raises(ServerError, match="idle for 0.3 s"):
                client.infer(**GOOD)


def test_a_new_client_takes_the_slot_of_the_longest_idle_one_when_all_are_taken():
    # pings every 0.3 s keep the idle connection open; they do not count as requests, nor do errors
    limits = dataclasses.replace(LIMITS, max_clients=2, evict_idle_s=1.0, ping_interval_s=0.3)
    with ServerThread(PolicyServer(EchoPolicy(), limits, port=0)) as running:
        with connect(running.uri, open_timeout=2, close_timeout=1) as idle, PolicyClient(running.uri, timeout_s=5) as active:
            protocol.unpack(idle.recv(timeout=5))
            with pytest.raises(ServerError, match="server busy: 2 clients connected, limit 2"):
                PolicyClient(running.uri, timeout_s=5)  # neither has been idle for 1 s yet
            time.sleep(1.2)
            idle.send(b"\xc1")
            assert idle.recv(timeout=5).startswith("malformed_message: not valid msgpack")
            np.testing.assert_array_equal(active.infer(**GOOD).actions, expected_actions(GOOD))
            with PolicyClient(running.uri, timeout_s=5) as newcomer:
                np.testing.assert_array_equal(newcomer.infer(**GOOD).actions, expected_actions(GOOD))
                with pytest.raises(ConnectionClosed) as closed:
                    idle.recv(timeout=5)
                assert closed.value.rcvd.code == 1000 and closed.value.rcvd.reason.endswith("s while the server was full")
                assert float(closed.value.rcvd.reason.split()[2]) >= 1.0
                np.testing.assert_array_equal(active.infer(**GOOD).actions, expected_actions(GOOD))
                assert running.server.clients == 2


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
        assert robot.loop.prompts == [config.pass_prompt] and len(robot.timings) == 3


def _concurrently(server, prompts, sizes=None):
    """Client 0 occupies the model with a slow request; the others arrive while it runs."""
    outcomes = {}

    def send(index, prompt):
        if index:
            assert MODEL_SLEEPING.wait(timeout=5)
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


@pytest.mark.parametrize("setting, message", [
    ("max_clients=0", "max_clients"),
    ("max_clinets=2", "did you mean 'max_clients'"),
    ("max_clients=two", "'max_clients': 'two' is not a valid int"),
])
def test_the_servers_own_set_errors_are_one_line_before_anything_loads(setting, message, tmp_path, capsys):
    from vla_jax.serve.__main__ import main

    missing = tmp_path / "no_checkpoint_here"
    assert main(["--checkpoint", str(missing), "--port", "0", "--set", setting]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error: --set: ")]
    assert len(errors) == 1 and message in errors[0] and "Traceback" not in err, err
    assert not missing.exists()
