"""Wire protocol between the robot interface and the model host: openpi's, msgpack over WebSocket.

This is the protocol of openpi's `WebsocketClientPolicy` (the `openpi-client` package), so that
client drives our server unchanged, and our own client (`vla_jax.serve.client`) speaks it too:

1. On connect the server sends one binary frame: the metadata map (the `PolicySpec` fields,
   `"protocol"`, `"limits"` and `"observation_spec"`: each key the server reads ->
   `{"shape": [...], "dtype": "..."}`, the prompt with dtype "str"), so a client can build a
   valid observation from it alone.
2. The client sends the bare observation map; the server answers `{"actions": float32 [K, A],
   "server_timing": {stage: ms}, "batch_worlds": int}`.
3. A request the server rejects (or a policy failure) is answered with a text frame
   `"<code>: <message>"` (openpi's client raises it as RuntimeError("Error in inference server:
   ...")); the connection stays open. The codes are the ``ERROR_*`` constants below. A message
   larger than the server's limit closes the connection with code 1009; a client over the limit
   gets the error frame and code 1013.

Observation keys (a camera's name in ``IMAGE_KEY``; `docs/ARCHITECTURE.md` has the table):

    observation/<camera>_image   uint8 [h, w, 3], any resolution (resized by the training transform)
    observation/state            float32 [H, 23] raw proprio history, oldest first
    prompt                       str

Batching over worlds is optional: a leading W axis on every array (`[W, h, w, 3]`, `[W, H, 23]`)
and a prompt that is a string or a list of W strings; the actions are then `[W, K, A]`.

numpy + msgpack only (the robot computer imports this without JAX). Nothing is ever pickled: the
only non-msgpack value is a numpy array, sent as openpi's msgpack_numpy map

    {b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": dtype.str such as "<f4", b"shape": [...]}

The decoder also takes the same map with str keys and dtype names ("float32"), for msgpack
libraries without bytes keys; either way the dtype comes from a whitelist and the byte count is
checked against dtype x shape on receipt.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np

from vla_jax.inference.policy import PolicySpec

PROTOCOL_VERSION = 2
ARRAY_TAG = "__ndarray__"
ARRAY_FIELDS = frozenset({ARRAY_TAG, "data", "dtype", "shape"})
ARRAY_DTYPES = frozenset({"bool", "uint8", "int32", "int64", "float16", "float32", "float64"})
# every spelling a whitelisted dtype arrives in -> the dtype of its bytes on the wire: the name
# (little-endian, as our encoder writes) and `dtype.str` in either byte order (openpi's encoder)
_WIRE_DTYPES = {
    spelling: wire
    for name in ARRAY_DTYPES
    for spelling, wire in (
        (name, np.dtype(name).newbyteorder("<")),
        (np.dtype(name).newbyteorder("<").str, np.dtype(name).newbyteorder("<")),
        (np.dtype(name).newbyteorder(">").str, np.dtype(name).newbyteorder(">")),
    )
}

IMAGE_KEY = "observation/{camera}_image"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"

ERROR_MALFORMED = "malformed_message"  # not msgpack, not a map, or a broken array encoding
ERROR_BAD_REQUEST = "bad_request"  # a missing or unexpected key
ERROR_BAD_OBSERVATION = "bad_observation"  # wrong shape, dtype, non-finite values, prompt
ERROR_BUSY = "server_busy"  # too many clients connected
ERROR_TIMEOUT = "timeout"  # inference took longer than the server allows
ERROR_INTERNAL = "internal_error"  # the policy raised; the server keeps serving
CLOSE_TOO_BIG = 1009  # WebSocket "message too big"
CLOSE_TRY_AGAIN = 1013  # WebSocket "try again later" (server busy)


class ProtocolError(ValueError):
    """A request the server rejects; ``code`` is one of the ERROR_* constants."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def error_text(code: str, message: str) -> str:
    """The text frame of an error reply."""
    return f"{code}: {message}"


def parse_error_text(text: str) -> tuple[str, str]:
    """(code, message) of an error frame; a frame without a known code is an internal error."""
    code, sep, message = text.partition(": ")
    known = (ERROR_MALFORMED, ERROR_BAD_REQUEST, ERROR_BAD_OBSERVATION, ERROR_BUSY, ERROR_TIMEOUT, ERROR_INTERNAL)
    return (code, message) if sep and code in known else (ERROR_INTERNAL, text)


def _encode_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype.name not in ARRAY_DTYPES:
            raise TypeError(f"protocol: array dtype {value.dtype} is not one of {sorted(ARRAY_DTYPES)}")
        little = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
        return {b"__ndarray__": True, b"data": little.tobytes(), b"dtype": little.dtype.str, b"shape": list(value.shape)}
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"protocol: cannot encode {type(value).__name__}; send numpy arrays, numbers, strings, lists, maps")


def _decode_array(obj: dict) -> Any:
    fields = {k.decode("utf-8", "replace") if isinstance(k, bytes) else k: v for k, v in obj.items()}
    if ARRAY_TAG not in fields:
        return obj
    if set(fields) != ARRAY_FIELDS:
        raise ProtocolError(ERROR_MALFORMED, f"array encoding must have keys dtype, shape, data; got {sorted(fields)}")
    dtype, shape, data = fields["dtype"], fields["shape"], fields["data"]
    if not isinstance(dtype, str) or dtype not in _WIRE_DTYPES:
        raise ProtocolError(ERROR_MALFORMED, f"array dtype {dtype!r} is not one of {sorted(ARRAY_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ProtocolError(ERROR_MALFORMED, f"array shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError(ERROR_MALFORMED, "array data must be msgpack bin bytes")
    wire_dtype = _WIRE_DTYPES[dtype]
    expected = math.prod(shape) * wire_dtype.itemsize
    if len(data) != expected:
        raise ProtocolError(
            ERROR_MALFORMED, f"array of dtype {dtype} and shape {shape} needs {expected} bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=wire_dtype).reshape(shape).astype(wire_dtype.newbyteorder("="), copy=False)


def pack(message: dict) -> bytes:
    """Encode a message map (numpy arrays included) to msgpack bytes."""
    return msgpack.packb(message, default=_encode_value, use_bin_type=True)


def unpack(data: bytes | str) -> dict:
    """Decode msgpack bytes to a message map; raises ProtocolError(ERROR_MALFORMED) on anything else."""
    if isinstance(data, str):
        raise ProtocolError(ERROR_MALFORMED, "messages must be binary msgpack frames, got a text frame")
    try:
        message = msgpack.unpackb(data, object_hook=_decode_array, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for broken input
        raise ProtocolError(ERROR_MALFORMED, f"not valid msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(message, dict):
        raise ProtocolError(ERROR_MALFORMED, f"a message must be a msgpack map, got {type(message).__name__}")
    return message


def parse_spec(message: dict) -> PolicySpec:
    """The PolicySpec of a metadata message."""
    names = [f.name for f in dataclasses.fields(PolicySpec)]
    missing = [n for n in names if n not in message]
    if missing:
        raise ProtocolError(ERROR_BAD_REQUEST, f"metadata message lacks {missing}")
    values = {n: message[n] for n in names}
    return PolicySpec(**{**values, "cameras": tuple(values["cameras"]), "prompts": tuple(values["prompts"])})


def image_keys(spec: PolicySpec) -> dict[str, str]:
    """camera -> its observation key."""
    return {camera: IMAGE_KEY.format(camera=camera) for camera in spec.cameras}


def observation_spec(spec: PolicySpec) -> dict[str, dict]:
    """Each observation key -> {"shape", "dtype"} of one world (a leading W axis is optional).

    image_size is the model's input resolution R: images of any size are resized to R x R by the
    training transform on the server.
    """
    image = {"shape": [spec.image_size, spec.image_size, 3], "dtype": "uint8"}
    return {
        **{key: image for key in image_keys(spec).values()},
        STATE_KEY: {"shape": [spec.proprio_history, spec.action_dim], "dtype": "float32"},
        PROMPT_KEY: {"shape": [], "dtype": "str"},
    }


def observation_message(images: dict[str, np.ndarray], proprio: np.ndarray, prompt: str | list[str]) -> dict:
    """The wire observation of camera -> image, a proprio history and prompt(s), any batching."""
    return {**{IMAGE_KEY.format(camera=c): image for c, image in images.items()}, STATE_KEY: proprio, PROMPT_KEY: prompt}


def validate_observation(observation: dict, spec: PolicySpec, max_worlds: int, max_prompt_chars: int) -> tuple[dict, bool]:
    """Check a wire observation against the policy's spec.

    Returns the policy's observations map (`{"images": {camera: uint8 [W, h, w, 3]}, "proprio":
    float32 [W, H, 23], "prompt": [W] str}`) and whether the request carried the W axis. Every
    failure raises ProtocolError(ERROR_BAD_REQUEST or ERROR_BAD_OBSERVATION) naming the key and
    the expected form.
    """
    keys = image_keys(spec)
    required = {*keys.values(), STATE_KEY, PROMPT_KEY}
    missing = sorted(required - set(observation))
    unexpected = sorted(map(str, set(observation) - required))
    if missing or unexpected:
        raise ProtocolError(
            ERROR_BAD_REQUEST,
            f"the observation must hold exactly the keys {sorted(required)}; missing {missing}, unexpected {unexpected}",
        )
    proprio = observation[STATE_KEY]
    history = [spec.proprio_history, spec.action_dim]
    if not isinstance(proprio, np.ndarray) or proprio.dtype != np.float32 or proprio.ndim not in (2, 3) or list(proprio.shape[-2:]) != history:
        got = f"{proprio.dtype} {list(proprio.shape)}" if isinstance(proprio, np.ndarray) else type(proprio).__name__
        h, a = history
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'{STATE_KEY}' must be float32 [{h}, {a}] (one world) or [W, {h}, {a}], got {got}")
    batched = proprio.ndim == 3
    n_worlds = proprio.shape[0] if batched else 1
    if not 1 <= n_worlds <= max_worlds:
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'{STATE_KEY}' holds {n_worlds} worlds; the server takes 1 to {max_worlds}")
    if not np.all(np.isfinite(proprio)):
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'{STATE_KEY}' holds NaN or infinite values")

    images = {}
    form = f"[{n_worlds}, height, width, 3]" if batched else "[height, width, 3]"
    for camera, key in keys.items():
        image = observation[key]
        # Any resolution: the policy resizes with the training transform (sending the camera's
        # native frames keeps the preprocessing identical to training's).
        ok = isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 + batched
        if not (ok and image.shape[-1] == 3 and (not batched or image.shape[0] == n_worlds) and min(image.shape[-3:-1]) >= 1):
            got = f"{image.dtype} {list(image.shape)}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ProtocolError(ERROR_BAD_OBSERVATION, f"'{key}' must be uint8 {form}, got {got}")
        images[camera] = image if batched else image[None]

    prompt = observation[PROMPT_KEY]
    prompts = [prompt] * n_worlds if isinstance(prompt, str) else prompt
    if not isinstance(prompts, list) or len(prompts) != n_worlds or not all(isinstance(p, str) for p in prompts):
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'{PROMPT_KEY}' must be a string" + (f" or a list of {n_worlds} strings" if batched else ""))
    for p in prompts:
        if not p or len(p) > max_prompt_chars:
            raise ProtocolError(
                ERROR_BAD_OBSERVATION, f"'{PROMPT_KEY}' must have 1 to {max_prompt_chars} characters, got {len(p)}"
            )
    return {"images": images, "proprio": proprio if batched else proprio[None], "prompt": prompts}, batched
