"""A checkpoint as a read-only mapping of tensor names to lazily read numpy arrays.

Accepted layouts: a directory with `model.safetensors.index.json` (sharded, as HF saves large
models), a directory holding `.safetensors` files, a single `.safetensors` file, or a PyTorch state
dict (`.bin`, `.pth`, `.pt`) loaded with `torch.load(weights_only=True)` (torch needed only then).
Shards are opened lazily and memory-mapped, so converting touches one tensor at a time.
"""

from __future__ import annotations

import json
from pathlib import Path

import ml_dtypes
import numpy as np

from vla_jax.weights.safetensors_io import SafetensorsFile

INDEX = "model.safetensors.index.json"
TORCH_SUFFIXES = (".bin", ".pth", ".pt")


class TensorSource:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._files: dict[str, SafetensorsFile] = {}
        self._torch: dict[str, np.ndarray] | None = None
        if self.path.is_dir() and (self.path / INDEX).exists():
            index = json.loads((self.path / INDEX).read_text())
            if "weight_map" not in index:
                raise ValueError(f"{self.path / INDEX}: no 'weight_map' field (expected {{name: shard file}})")
            self._shard_of = {name: self.path / shard for name, shard in index["weight_map"].items()}
        elif self.path.is_dir():
            shards = sorted(self.path.glob("*.safetensors"))
            torch_files = sorted(p for s in TORCH_SUFFIXES for p in self.path.glob(f"*{s}"))
            if not shards and not torch_files:
                raise FileNotFoundError(f"{self.path}: no {INDEX}, *.safetensors or PyTorch state dict found")
            if shards:
                self._shard_of = {name: shard for shard in shards for name in self._open(shard).keys()}
            else:
                self._load_torch(torch_files[0])
        elif self.path.suffix == ".safetensors":
            self._shard_of = {name: self.path for name in self._open(self.path).keys()}
        elif self.path.suffix in TORCH_SUFFIXES:
            self._load_torch(self.path)
        else:
            raise ValueError(f"{self.path}: expected a checkpoint directory, a .safetensors file or a "
                             f"PyTorch state dict ({', '.join(TORCH_SUFFIXES)})")

    def _open(self, shard: Path) -> SafetensorsFile:
        if shard not in self._files:
            if not shard.exists():
                raise FileNotFoundError(f"{shard}: shard named in {self.path / INDEX} does not exist")
            self._files[shard] = SafetensorsFile(shard)
        return self._files[shard]

    def _load_torch(self, file: Path) -> None:
        import torch  # only for PyTorch-format checkpoints

        state = torch.load(file, map_location="cpu", weights_only=True, mmap=True)
        if not isinstance(state, dict):
            raise ValueError(f"{file}: expected a state dict (name -> tensor), got {type(state).__name__}")
        def to_numpy(t):
            if t.dtype == torch.bfloat16:
                return t.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
            return t.numpy()
        self._torch = {name: to_numpy(t) for name, t in state.items()}
        self._shard_of = {name: file for name in state}

    def keys(self) -> list[str]:
        return list(self._shard_of)

    def __contains__(self, name: str) -> bool:
        return name in self._shard_of

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._torch[name].shape) if self._torch is not None else self._open(self._shard_of[name]).shape(name)

    def dtype(self, name: str) -> np.dtype:
        return self._torch[name].dtype if self._torch is not None else self._open(self._shard_of[name]).dtype(name)

    def read(self, name: str) -> np.ndarray:
        return self._torch[name] if self._torch is not None else self._open(self._shard_of[name]).read(name)
