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
libraries without bytes keys (one array map holds one kind of key); either way the dtype comes
from a whitelist and the byte count is checked against dtype x shape on receipt.

Before anything is built, ``count_objects`` reads the frame's msgpack headers and refuses a frame
of more than ``max_objects`` objects or nested deeper than ``MAX_NESTING``: a valid observation
is under a hundred objects three deep, while a 16 MB frame can hold 16 million empty maps that
take seconds and a gigabyte to build. Error messages quote at most ``ECHO_CHARS`` characters of
any client value, so a reply never grows with what was sent.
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
MAX_OBJECTS = 1024  # msgpack objects in one message (every key, value and element counts one)
MAX_NESTING = 8  # containers inside containers; an observation nests 3 deep (map, array map, shape)
ECHO_CHARS = 64  # of a client's value quoted in an error message
MAX_ERROR_CHARS = 1024  # of an error message: policy exceptions can quote their input too
CLOSE_TOO_BIG = 1009  # WebSocket "message too big"
CLOSE_TRY_AGAIN = 1013  # WebSocket "try again later" (server busy)


class ProtocolError(ValueError):
    """A request the server rejects; ``code`` is one of the ERROR_* constants."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def error_text(code: str, message: str) -> str:
    """The text frame of an error reply, cut to MAX_ERROR_CHARS."""
    return cut(f"{code}: {message}", MAX_ERROR_CHARS)


def cut(text: str, limit: int = ECHO_CHARS) -> str:
    """text, or its first limit - 3 characters and "..." """
    return text if len(text) <= limit else text[: limit - 3] + "..."


def clip(value: Any) -> str:
    """repr of a client's value, cut to ECHO_CHARS (long strings are cut before repr is taken)."""
    if isinstance(value, (str, bytes)) and len(value) > ECHO_CHARS:
        return repr(value[:ECHO_CHARS]) + "..."
    return cut(repr(value))


def clip_keys(keys, shown: int = 8) -> str:
    """A sorted list of a client's keys as "['a', b'b']", each clipped, at most ``shown`` of them."""
    ordered = sorted(keys, key=lambda k: (isinstance(k, bytes), k))  # str and bytes do not compare
    listed = ", ".join(clip(k) for k in ordered[:shown])
    return f"[{listed}" + (f", and {len(ordered) - shown} more]" if len(ordered) > shown else "]")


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
    if len({type(k) for k in obj}) > 1:  # b"data" and "data" would both be read as the one field
        raise ProtocolError(ERROR_MALFORMED, f"array encoding mixes str and bytes keys: {clip_keys(obj)}")
    if set(fields) != ARRAY_FIELDS:
        raise ProtocolError(ERROR_MALFORMED, f"array encoding must have keys dtype, shape, data; got {clip_keys(fields)}")
    dtype, shape, data = fields["dtype"], fields["shape"], fields["data"]
    if not isinstance(dtype, str) or dtype not in _WIRE_DTYPES:
        raise ProtocolError(ERROR_MALFORMED, f"array dtype {clip(dtype)} is not one of {sorted(ARRAY_DTYPES)}")
    # bool is an int subclass; a shape of True/False is not what any encoder writes
    if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
        raise ProtocolError(ERROR_MALFORMED, f"array shape must be a list of non-negative ints, got {clip(shape)}")
    if len(shape) > 64:  # also keeps the byte count below printed ints' 4300-digit limit
        raise ProtocolError(ERROR_MALFORMED, f"array has {len(shape)} axes; numpy takes at most 64")
    if not isinstance(data, bytes):
        raise ProtocolError(ERROR_MALFORMED, "array data must be msgpack bin bytes")
    wire_dtype = _WIRE_DTYPES[dtype]
    expected = math.prod(shape) * wire_dtype.itemsize
    if len(data) != expected:
        raise ProtocolError(
            ERROR_MALFORMED, f"array of dtype {dtype} and shape {clip(shape)} needs {cut(str(expected))} bytes, got {len(data)}"
        )
    try:  # numpy refuses an empty array whose other axes overflow its size
        array = np.frombuffer(data, dtype=wire_dtype).reshape(shape)
    except ValueError as exc:
        raise ProtocolError(ERROR_MALFORMED, f"array of shape {clip(shape)} cannot be built: {cut(str(exc))}") from None
    return array.astype(wire_dtype.newbyteorder("="), copy=False)

# msgpack header byte -> bytes of the length field that follows it (str, bin) or of the payload
# (numbers); containers and extension types are handled apart.
_LENGTH_FIELD = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4}
_FIXED_PAYLOAD = {0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
_CONTAINER = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}  # -> (count bytes, items per count)


def count_objects(data: bytes, max_objects: int = MAX_OBJECTS, max_nesting: int = MAX_NESTING) -> int:
    """msgpack objects in ``data`` (every map key, value and array element counts one), read from
    the headers alone without building anything, so the cost is at most max_objects steps whatever
    the frame holds. Raises ProtocolError(ERROR_MALFORMED) past either limit or on an extension
    type; stops quietly at bytes that are not msgpack, which the decoder then rejects by name."""
    pos, objects, remaining = 0, 0, [1]  # remaining: items still to read in each open container
    while remaining:
        if remaining[-1] == 0:
            remaining.pop()
            continue
        remaining[-1] -= 1
        objects += 1
        if objects > max_objects:
            raise ProtocolError(ERROR_MALFORMED, f"more than {max_objects} msgpack objects in one message")
        if pos >= len(data):
            break
        head = data[pos]
        pos += 1
        items = 0
        if 0x80 <= head <= 0x8F:
            items = 2 * (head & 0x0F)
        elif 0x90 <= head <= 0x9F:
            items = head & 0x0F
        elif 0xA0 <= head <= 0xBF:
            pos += head & 0x1F
        elif head in _LENGTH_FIELD:
            width = _LENGTH_FIELD[head]
            pos += width + int.from_bytes(data[pos : pos + width], "big")
        elif head in _FIXED_PAYLOAD:
            pos += _FIXED_PAYLOAD[head]
        elif head in _CONTAINER:
            width, per = _CONTAINER[head]
            items = per * int.from_bytes(data[pos : pos + width], "big")
            pos += width
        elif 0xC7 <= head <= 0xC9 or 0xD4 <= head <= 0xD8:
            raise ProtocolError(ERROR_MALFORMED, "msgpack extension types are not part of the protocol")
        elif head == 0xC1:
            break  # never used by msgpack
        # else: nil, bool or a fixint, one byte
        if items:
            remaining.append(items)
            if len(remaining) - 1 > max_nesting:
                raise ProtocolError(ERROR_MALFORMED, f"msgpack nested deeper than {max_nesting}")
    return objects


def observation_objects(spec: PolicySpec, max_worlds: int) -> int:
    """msgpack objects in the largest valid observation (max_worlds worlds, a list of prompts), as
    count_objects counts them: the limit on objects must be at least this."""
    def array(ndim):  # the map, its keys and values, the shape's ints
        return 1 + 2 * len(ARRAY_FIELDS) + ndim

    n_cameras = len(spec.cameras)
    return 1 + (n_cameras + 2) + n_cameras * array(4) + array(3) + 1 + max_worlds


def pack(message: dict) -> bytes:
    """Encode a message map (numpy arrays included) to msgpack bytes."""
    return msgpack.packb(message, default=_encode_value, use_bin_type=True)


def unpack(data: bytes | str, max_objects: int = MAX_OBJECTS) -> dict:
    """Decode msgpack bytes to a message map; raises ProtocolError(ERROR_MALFORMED) on anything else,
    a message of more than max_objects objects (see count_objects) included, before decoding it."""
    if isinstance(data, str):
        raise ProtocolError(ERROR_MALFORMED, "messages must be binary msgpack frames, got a text frame")
    count_objects(data, max_objects)
    try:
        message = msgpack.unpackb(data, object_hook=_decode_array, raw=False, strict_map_key=True,
                                  max_array_len=max_objects, max_map_len=max_objects)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for broken input
        raise ProtocolError(ERROR_MALFORMED, f"not valid msgpack: {type(exc).__name__}: {cut(str(exc))}") from None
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
    unexpected = set(observation) - required
    if missing or unexpected:
        raise ProtocolError(
            ERROR_BAD_REQUEST,
            f"the observation must hold exactly the keys {sorted(required)}; missing {missing}, unexpected {clip_keys(unexpected)}",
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
