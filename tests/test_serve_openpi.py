"""openpi's own client, unmodified, drives our server: metadata on connect, actions, errors.

`openpi-client` is installed without its declared dependencies (requirements-test.txt; the module
is skipped without it); the first test proves the client code is upstream's byte for byte, so what
the other tests exercise is the same `WebsocketClientPolicy` a lab's robot code already runs.
"""

import base64
import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest
pytest.importorskip("openpi_client", reason="openpi-client is not installed: pip install --no-deps openpi-client==0.1.2")
from openpi_client import msgpack_numpy  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from vla_jax.serve import protocol
from vla_jax.serve.server import PolicyServer, ServerThread
from tests.serve_fixtures import CAMERAS, LIMITS, A, EchoPolicy, H, K, R, expected_actions

# sha256 of the files in openpi-client 0.1.2's wheel, from the upstream wheel's RECORD
UPSTREAM_RECORD = {
    "websocket_client_policy.py": "IYdWHjPuxf7FXt1_nrg97w1YD-k_Z9VsJV8ZQ2pRu3I",
    "msgpack_numpy.py": "wEVolI_O5StpHjvkts_7dZ9-ea1nUw_NXSMJWg0TwFc",
    "base_policy.py": "iOmODwYpPzxHZ9tnUGFmTEu6EvhyQroeZDd9G43oBp4",
}


@pytest.fixture(scope="module")
def server():
    with ServerThread(PolicyServer(EchoPolicy(), LIMITS, port=0)) as running:
        yield running


@pytest.fixture
def openpi(server):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    yield policy
    policy._ws.close()  # the client has no close(); leaving it open would hold a server slot


def from_metadata(metadata, seed, n_worlds=None, prompt="pick"):
    """An observation built from the metadata's observation_spec alone (optionally W worlds)."""
    rng = np.random.default_rng(seed)
    lead = [] if n_worlds is None else [n_worlds]
    obs = {}
    for key, field in metadata["observation_spec"].items():
        shape = lead + field["shape"]
        if field["dtype"] == "str":
            obs[key] = prompt
        elif field["dtype"] == "uint8":
            obs[key] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            obs[key] = rng.normal(size=shape).astype(field["dtype"])
    return obs


def ours(obs):
    """The same observation in the policy's own layout, for the expected chunk."""
    batched = obs[protocol.STATE_KEY].ndim == 3
    images = {c: obs[protocol.IMAGE_KEY.format(camera=c)] for c in CAMERAS}
    if not batched:
        images = {c: image[None] for c, image in images.items()}
    proprio = obs[protocol.STATE_KEY] if batched else obs[protocol.STATE_KEY][None]
    return {"images": images, "proprio": proprio, "prompt": obs[protocol.PROMPT_KEY]}


def test_the_installed_client_is_upstreams_code():
    package = Path(importlib.util.find_spec("openpi_client").origin).parent
    for name, digest in UPSTREAM_RECORD.items():
        got = base64.urlsafe_b64encode(hashlib.sha256((package / name).read_bytes()).digest()).rstrip(b"=").decode()
        assert got == digest, name


def test_metadata_on_connect_describes_every_observation_key(openpi):
    metadata = openpi.get_server_metadata()
    assert protocol.parse_spec(metadata) == EchoPolicy.spec
    image = {"shape": [R, R, 3], "dtype": "uint8"}
    assert metadata["observation_spec"] == {
        **{f"observation/{c}_image": image for c in CAMERAS},
        "observation/state": {"shape": [H, A], "dtype": "float32"},
        "prompt": {"shape": [], "dtype": "str"},
    }


def test_infer_with_a_plain_dict_of_arrays_returns_the_policy_chunk(openpi):
    obs = from_metadata(openpi.get_server_metadata(), seed=1)
    result = openpi.infer(obs)
    assert result["actions"].dtype == np.float32 and result["actions"].shape == (K, A)
    np.testing.assert_array_equal(result["actions"], expected_actions(ours(obs))[0])
    assert result["batch_worlds"] == 1 and result["server_timing"]["server_ms"] >= result["server_timing"]["model_ms"] >= 0
    batched = from_metadata(openpi.get_server_metadata(), seed=2, n_worlds=3)
    batched["prompt"] = ["a", "bb", "ccc"]
    result = openpi.infer(batched)
    assert result["actions"].shape == (3, K, A)
    np.testing.assert_array_equal(result["actions"], expected_actions(ours(batched)))


def test_errors_arrive_as_openpi_reports_them_and_the_connection_keeps_serving(openpi):
    obs = from_metadata(openpi.get_server_metadata(), seed=3)
    with pytest.raises(RuntimeError, match="Error in inference server:\nbad_observation: 'observation/state' holds NaN"):
        openpi.infer({**obs, "observation/state": np.full((H, A), np.nan, np.float32)})
    with pytest.raises(RuntimeError, match=r"bad_request: .*missing \['observation/top_image'\]"):
        openpi.infer({k: v for k, v in obs.items() if k != "observation/top_image"})
    with pytest.raises(RuntimeError, match="internal_error: policy failed: ValueError: the model refuses"):
        openpi.infer({**obs, "prompt": "raise"})
    np.testing.assert_array_equal(openpi.infer(obs)["actions"], expected_actions(ours(obs))[0])


def test_our_encoder_and_openpis_decode_to_the_same_arrays():
    arrays = {"u8": np.arange(24, dtype=np.uint8).reshape(2, 3, 4), "f32": np.float32([[1.5, -2.0]]),
              "bool": np.array([True, False]), "i64": np.array([-(2**40)], np.int64)}
    for decoded in (msgpack_numpy.unpackb(protocol.pack(arrays)), protocol.unpack(msgpack_numpy.packb(arrays))):
        for name, array in arrays.items():
            assert decoded[name].dtype == array.dtype and decoded[name].shape == array.shape
            np.testing.assert_array_equal(decoded[name], array)
