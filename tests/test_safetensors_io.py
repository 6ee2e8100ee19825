"""safetensors reading through the library and the streaming writer, checked against each other.

Each direction is checked against the `safetensors` package's own numpy writer or reader, so
our writer's header layout and the lazy reader's dtype mapping agree with the format's reference
implementation bit for bit.
"""

import json
import struct

import ml_dtypes
import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from vla_jax.weights.safetensors_io import SafetensorsFile, write_streaming

TENSORS = {
    "f32": np.arange(12, dtype=np.float32).reshape(3, 4) / 7.0,
    "bf16": (np.arange(6, dtype=np.float32) - 2.5).astype(ml_dtypes.bfloat16).reshape(2, 3),
    "i64": np.array([-(2**40), 0, 2**40], np.int64),
    "u8": np.arange(5, dtype=np.uint8),
    "bool": np.array([[True, False], [False, True]]),
    "f16": np.float16([0.5, -65504.0]),
    "empty": np.zeros((0, 3), np.float32),
    "scalar": np.array(3.5, np.float32),
}


def _assert_same_bits(got, want):
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got.reshape(-1).view(np.uint8), want.reshape(-1).view(np.uint8))


def test_streamed_file_reads_back_through_the_library_with_its_metadata(tmp_path):
    path = tmp_path / "streamed.safetensors"
    produced = []

    def produce(name):
        produced.append(name)
        return TENSORS[name]

    specs = [(name, array.shape, array.dtype) for name, array in TENSORS.items()]
    write_streaming(path, specs, produce, metadata={"kind": "test"})
    assert produced == list(TENSORS)  # one tensor at a time, in the declared order
    loaded = load_file(path)
    assert sorted(loaded) == sorted(TENSORS)
    for name, array in TENSORS.items():
        _assert_same_bits(loaded[name], array)
    with safe_open(path, framework="numpy") as f:
        assert f.metadata() == {"kind": "test"}
    (length,) = struct.unpack("<Q", path.read_bytes()[:8])
    assert (8 + length) % 8 == 0  # the data starts 8-byte aligned, as the format recommends


def test_library_written_file_is_read_lazily_with_shapes_and_dtypes(tmp_path):
    path = tmp_path / "library.safetensors"
    save_file(TENSORS, path)
    file = SafetensorsFile(path)
    assert sorted(file.keys()) == sorted(TENSORS)
    for name, array in TENSORS.items():
        assert file.shape(name) == array.shape and file.dtype(name) == array.dtype
        _assert_same_bits(file.read(name), array)


def test_a_declared_shape_the_producer_does_not_keep_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"tensor w produced shape \(2, 2\), declared \(4,\)"):
        write_streaming(tmp_path / "x.safetensors", [("w", (4,), np.float32)], lambda name: np.zeros((2, 2), np.float32))


def test_unreadable_files_and_unsupported_dtypes_are_refused_by_name(tmp_path):
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(struct.pack("<Q", 16) + b"{not json......}")
    with pytest.raises(ValueError, match=r"broken\.safetensors: not a readable safetensors file"):
        SafetensorsFile(broken)
    header = json.dumps({"q": {"dtype": "F8_E5M2", "shape": [2], "data_offsets": [0, 2]}}).encode()
    header += b" " * (-len(header) % 8)
    fp8 = tmp_path / "fp8.safetensors"
    fp8.write_bytes(struct.pack("<Q", len(header)) + header + b"\x3c\x40")
    file = SafetensorsFile(fp8)
    assert file.shape("q") == (2,)
    with pytest.raises(ValueError, match=r"fp8\.safetensors: tensor q has dtype F8_E5M2, expected one of"):
        file.read("q")
