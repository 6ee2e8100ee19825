"""Wire protocol between the robot interface and the model host: msgpack maps over WebSocket.

numpy + msgpack only (the robot computer imports this without JAX). Nothing is ever pickled: the
only non-msgpack value is a numpy array, sent as an explicit map

    {"__ndarray__": 1, "dtype": "float32", "shape": [W, H, 23], "data": <little-endian C-order bytes>}

with the dtype from a whitelist, and the byte count checked against dtype x shape on receipt.

Messages (every one a msgpack map with a "type"):

    request                                        reply
    {"type": "health"}                             {"type": "health", "status": "ok", "uptime_s", "served"}
    {"type": "metadata"}                           {"type": "metadata", **PolicySpec fields, "limits": {...}}
    {"type": "infer", "id": int,                   {"type": "actions", "id", "actions": float32 [W, K, 23],
     "observation": {                               "timing": {"receive_ms", "queue_ms", "preprocess_ms",
       "images": {camera: uint8 [W, h, w, 3]},                 "model_ms", "decode_ms", "server_ms"}}
       "proprio": float32 [W, H, 23],
       "prompt": str or [W] str}}
    anything invalid                               {"type": "error", "id" (if known), "error": code, "message"}

Error codes are the ``ERROR_*`` constants below. A message larger than the server's limit cannot be
read at all: the server closes that connection with WebSocket code 1009 and a reason naming the
limit (the client raises it as a ServerError).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
ARRAY_TAG = "__ndarray__"
ARRAY_DTYPES = frozenset({"bool", "uint8", "int32", "int64", "float16", "float32", "float64"})

ERROR_MALFORMED = "malformed_message"  # not msgpack, not a map, or a broken array encoding
ERROR_BAD_REQUEST = "bad_request"  # unknown type, missing or unexpected key
ERROR_BAD_OBSERVATION = "bad_observation"  # wrong camera set, shape, dtype, non-finite values, prompt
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


def _encode_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype.name not in ARRAY_DTYPES:
            raise TypeError(f"protocol: array dtype {value.dtype} is not one of {sorted(ARRAY_DTYPES)}")
        little = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
        return {ARRAY_TAG: 1, "dtype": value.dtype.name, "shape": list(value.shape), "data": little.tobytes()}
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"protocol: cannot encode {type(value).__name__}; send numpy arrays, numbers, strings, lists, maps")


def _decode_array(obj: dict) -> Any:
    if ARRAY_TAG not in obj:
        return obj
    if set(obj) != {ARRAY_TAG, "dtype", "shape", "data"}:
        raise ProtocolError(ERROR_MALFORMED, f"array encoding must have keys dtype, shape, data; got {sorted(obj)}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if dtype not in ARRAY_DTYPES:
        raise ProtocolError(ERROR_MALFORMED, f"array dtype {dtype!r} is not one of {sorted(ARRAY_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ProtocolError(ERROR_MALFORMED, f"array shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError(ERROR_MALFORMED, "array data must be msgpack bin bytes")
    np_dtype = np.dtype(dtype).newbyteorder("<")
    expected = math.prod(shape) * np_dtype.itemsize
    if len(data) != expected:
        raise ProtocolError(
            ERROR_MALFORMED, f"array of dtype {dtype} and shape {shape} needs {expected} bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=np_dtype).reshape(shape).astype(np.dtype(dtype), copy=False)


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


def error_reply(code: str, message: str, request_id: Any = None) -> dict:
    reply = {"type": "error", "error": code, "message": message}
    if request_id is not None:
        reply["id"] = request_id
    return reply


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What a served policy expects and returns; sent as the metadata message.

    image_size is the model's input resolution R: images of any size are resized to R x R by the
    training transform on the server.
    """

    cameras: tuple[str, ...]
    image_size: int
    proprio_history: int
    action_chunk: int
    action_dim: int
    prompts: tuple[str, ...]
    model_size: str
    n_params: int

    def to_message(self) -> dict:
        return {**dataclasses.asdict(self), "cameras": list(self.cameras), "prompts": list(self.prompts)}

    @classmethod
    def from_message(cls, message: dict) -> "PolicySpec":
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in message]
        if missing:
            raise ProtocolError(ERROR_BAD_REQUEST, f"metadata message lacks {missing}")
        values = {n: message[n] for n in names}
        return cls(**{**values, "cameras": tuple(values["cameras"]), "prompts": tuple(values["prompts"])})


def _require_keys(where: str, message: dict, required: set[str], optional: set[str] = frozenset()) -> None:
    if not isinstance(message, dict):
        raise ProtocolError(ERROR_BAD_REQUEST, f"{where} must be a map, got {type(message).__name__}")
    missing = sorted(required - set(message))
    unexpected = sorted(set(message) - required - optional)
    if missing:
        raise ProtocolError(ERROR_BAD_REQUEST, f"{where} is missing key(s) {missing}")
    if unexpected:
        raise ProtocolError(ERROR_BAD_REQUEST, f"{where} has unexpected key(s) {unexpected}; allowed {sorted(required | optional)}")


def parse_request(message: dict) -> tuple[str, Any]:
    """Check a request's envelope; returns (type, id). The observation is checked separately."""
    kind = message.get("type")
    if kind in ("health", "metadata"):
        _require_keys(f"a {kind!r} request", message, {"type"})
        return kind, None
    if kind == "infer":
        _require_keys("an 'infer' request", message, {"type", "id", "observation"})
        if not isinstance(message["id"], int) or isinstance(message["id"], bool):
            raise ProtocolError(ERROR_BAD_REQUEST, f"'id' must be an integer, got {message['id']!r}")
        return kind, message["id"]
    raise ProtocolError(ERROR_BAD_REQUEST, f"'type' must be one of 'health', 'metadata', 'infer'; got {kind!r}")


def validate_observation(observation: Any, spec: PolicySpec, max_worlds: int, max_prompt_chars: int) -> dict:
    """Check an observation against the policy's spec; returns it with prompts as a [W] list.

    Every failure raises ProtocolError(ERROR_BAD_OBSERVATION or ERROR_BAD_REQUEST) naming the
    field and the expected form.
    """
    _require_keys("'observation'", observation, {"images", "proprio", "prompt"})
    images, proprio, prompt = observation["images"], observation["proprio"], observation["prompt"]
    if not isinstance(proprio, np.ndarray):
        raise ProtocolError(ERROR_BAD_OBSERVATION, "'proprio' must be an encoded array float32 [W, H, 23]")
    n_worlds = proprio.shape[0] if proprio.ndim == 3 else None
    expected = (n_worlds, spec.proprio_history, spec.action_dim)
    if proprio.dtype != np.float32 or proprio.ndim != 3 or proprio.shape[1:] != expected[1:]:
        raise ProtocolError(
            ERROR_BAD_OBSERVATION,
            f"'proprio' must be float32 [W, {spec.proprio_history}, {spec.action_dim}], got {proprio.dtype} {list(proprio.shape)}",
        )
    if not 1 <= n_worlds <= max_worlds:
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'proprio' holds {n_worlds} worlds; the server takes 1 to {max_worlds}")
    if not np.all(np.isfinite(proprio)):
        raise ProtocolError(ERROR_BAD_OBSERVATION, "'proprio' holds NaN or infinite values")

    if not isinstance(images, dict):
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'images' must be a map camera -> uint8 array, cameras {list(spec.cameras)}")
    missing = [c for c in spec.cameras if c not in images]
    unknown = sorted(set(images) - set(spec.cameras))
    if missing or unknown:
        raise ProtocolError(
            ERROR_BAD_OBSERVATION, f"'images' must hold exactly cameras {list(spec.cameras)}; missing {missing}, unknown {unknown}"
        )
    for camera in spec.cameras:
        image = images[camera]
        # Any resolution: the policy resizes with the training transform (sending the camera's
        # native frames keeps the preprocessing identical to training's).
        ok = isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 4
        if not (ok and image.shape[0] == n_worlds and image.shape[3] == 3 and min(image.shape[1:3]) >= 1):
            got = f"{image.dtype} {list(image.shape)}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ProtocolError(ERROR_BAD_OBSERVATION, f"'images.{camera}' must be uint8 [{n_worlds}, height, width, 3], got {got}")

    prompts = [prompt] * n_worlds if isinstance(prompt, str) else prompt
    if not isinstance(prompts, list) or len(prompts) != n_worlds or not all(isinstance(p, str) for p in prompts):
        raise ProtocolError(ERROR_BAD_OBSERVATION, f"'prompt' must be a string or a list of {n_worlds} strings")
    for p in prompts:
        if not p or len(p) > max_prompt_chars:
            raise ProtocolError(
                ERROR_BAD_OBSERVATION, f"'prompt' must have 1 to {max_prompt_chars} characters, got {len(p)}"
            )
    return {"images": {c: images[c] for c in spec.cameras}, "proprio": proprio, "prompt": prompts}
