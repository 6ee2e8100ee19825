"""safetensors files: lazy reading through the `safetensors` library, and a streaming writer.

The format (https://github.com/huggingface/safetensors): an 8-byte little-endian header length, a
JSON header mapping each name to {"dtype", "shape", "data_offsets": [begin, end]} relative to the
end of the header, then the raw little-endian bytes. Reading goes through
`safe_open(..., framework="numpy")`, which memory-maps the file, so a tensor costs memory only when
it is read; bfloat16 comes back as `ml_dtypes.bfloat16` (the dtype JAX uses). The library's writers
take every tensor in memory at once, so writing stays here: the header is laid out from known
shapes first, then each tensor is streamed to disk as it is produced.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Callable, Iterable

import ml_dtypes
import numpy as np
from safetensors import SafetensorError, safe_open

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
        try:
            self._file = safe_open(self.path, framework="numpy")
        except SafetensorError as e:
            raise ValueError(f"{self.path}: not a readable safetensors file ({e})") from None

    def keys(self) -> list[str]:
        return list(self._file.keys())

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._file.get_slice(name).get_shape())

    def dtype(self, name: str) -> np.dtype:
        code = self._file.get_slice(name).get_dtype()
        if code not in DTYPES:
            raise ValueError(f"{self.path}: tensor {name} has dtype {code}, expected one of {sorted(DTYPES)}")
        return DTYPES[code]

    def read(self, name: str) -> np.ndarray:
        self.dtype(name)  # an unsupported dtype is refused by name before any bytes are read
        return self._file.get_tensor(name)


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
            array = np.require(produce(name), dtype=dtype, requirements="C")  # keeps 0-d tensors 0-d
            if array.shape != tuple(shape):
                raise ValueError(f"{path}: tensor {name} produced shape {array.shape}, declared {tuple(shape)}")
            # a flat byte view of the buffer itself: no second copy of a large tensor, and the
            # buffer protocol cannot export ml_dtypes' bfloat16 directly
            f.write(array.reshape(-1).view(np.uint8).data)
