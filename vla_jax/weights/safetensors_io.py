"""Streaming safetensors reading and writing with numpy only (no torch, no second copy in memory).

The format (https://github.com/huggingface/safetensors): an 8-byte little-endian header length, a
JSON header mapping each name to {"dtype", "shape", "data_offsets": [begin, end]} relative to the
end of the header, then the raw little-endian bytes. Reading memory-maps the file, so a tensor
costs memory only when it is used; bfloat16 comes back as `ml_dtypes.bfloat16` (the dtype JAX
uses). Writing lays out the header from known shapes first, then streams each tensor to disk.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Callable, Iterable

import ml_dtypes
import numpy as np

DTYPES = {
    "F64": np.dtype(np.float64), "F32": np.dtype(np.float32), "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8), "BOOL": np.dtype(np.bool_),
}
NAMES = {v: k for k, v in DTYPES.items()}


class SafetensorsFile:
    """Lazy read access to one .safetensors file: `shape(name)`, `dtype(name)`, `read(name)`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        with open(self.path, "rb") as f:
            (length,) = struct.unpack("<Q", f.read(8))
            try:
                header = json.loads(f.read(length))
            except json.JSONDecodeError as e:
                raise ValueError(f"{self.path}: the safetensors header is not valid JSON ({e})") from e
        header.pop("__metadata__", None)
        self.header = header
        self.data_start = 8 + length
        self._map = np.memmap(self.path, dtype=np.uint8, mode="r")

    def keys(self) -> list[str]:
        return list(self.header)

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self.header[name]["shape"])

    def dtype(self, name: str) -> np.dtype:
        code = self.header[name]["dtype"]
        if code not in DTYPES:
            raise ValueError(f"{self.path}: tensor {name} has dtype {code}, expected one of {sorted(DTYPES)}")
        return DTYPES[code]

    def read(self, name: str) -> np.ndarray:
        begin, end = self.header[name]["data_offsets"]
        raw = self._map[self.data_start + begin:self.data_start + end]
        return raw.view(self.dtype(name)).reshape(self.shape(name))


def write_streaming(path: str | Path, specs: Iterable[tuple[str, tuple[int, ...], np.dtype]],
                    produce: Callable[[str], np.ndarray], metadata: dict[str, str] | None = None) -> None:
    """Write tensors named by `specs` (name, shape, dtype), calling `produce(name)` one at a time."""
    specs = list(specs)
    header, offset = {}, 0
    for name, shape, dtype in specs:
        size = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        header[name] = {"dtype": NAMES[np.dtype(dtype)], "shape": list(shape), "data_offsets": [offset, offset + size]}
        offset += size
    if metadata:
        header["__metadata__"] = metadata
    encoded = json.dumps(header).encode()
    encoded += b" " * (-len(encoded) % 8)  # the format recommends an 8-byte aligned data start
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for name, shape, dtype in specs:
            array = np.ascontiguousarray(produce(name), dtype=dtype)
            if array.shape != tuple(shape):
                raise ValueError(f"{path}: tensor {name} produced shape {array.shape}, declared {tuple(shape)}")
            f.write(array.data)  # the buffer itself: no second copy of a large tensor
