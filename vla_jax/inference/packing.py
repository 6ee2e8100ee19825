"""A parameter tree whose small leaves travel as one flat buffer per dtype.

Why: a compiled call's host-side cost grows with the number of argument buffers it is handed. At
the `paper` size the inference tree has 1,220 leaves, 666 of them biases, norm scales and layer
scales (vectors); on an H100 the host spent ~5 ms per call handling the buffers before the first
kernel ran, against a ~22 ms GPU program (docs/PERFORMANCE.md). Packing every leaf of at
most `max_vector_ndim` dimensions into one concatenated buffer per dtype halves the buffer count;
inside the compiled program `unpack` cuts the leaves back out with static slices, which XLA fuses
into their consumers (norms, bias adds), so the packing costs no device work.

Matrices stay separate buffers: a slice feeding a matrix product would be copied on every call.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Slot:
    """Where one leaf lives: in `matrices[index]`, or `buffers[index][offset:offset + size]`."""

    packed: bool
    index: int
    offset: int = 0
    shape: tuple[int, ...] = ()


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class PackedTree:
    """`matrices` and `buffers` are the arrays (pytree children); `treedef` and `slots` are static."""

    matrices: tuple[jax.Array, ...]
    buffers: tuple[jax.Array, ...]
    treedef: Any
    slots: tuple[Slot, ...]

    def tree_flatten(self):
        return (self.matrices, self.buffers), (self.treedef, self.slots)

    @classmethod
    def tree_unflatten(cls, static, children):
        return cls(*children, *static)

    def unpack(self) -> Any:
        """The original tree (equal leaf for leaf, same dtypes and shapes)."""
        leaves = []
        for slot in self.slots:
            if slot.packed:
                size = math.prod(slot.shape)
                flat = jax.lax.slice_in_dim(self.buffers[slot.index], slot.offset, slot.offset + size)
                leaves.append(flat.reshape(slot.shape))
            else:
                leaves.append(self.matrices[slot.index])
        return jax.tree.unflatten(self.treedef, leaves)


def pack(tree: Any, max_vector_ndim: int = 1) -> PackedTree:
    """Leaves of ndim <= `max_vector_ndim` concatenated into one buffer per dtype (in leaf order)."""
    leaves, treedef = jax.tree.flatten(tree)
    dtypes = sorted({np.dtype(x.dtype).str for x in leaves if x.ndim <= max_vector_ndim})
    pieces: dict[str, list] = {d: [] for d in dtypes}
    offsets = dict.fromkeys(dtypes, 0)
    matrices, slots = [], []
    for leaf in leaves:
        if leaf.ndim <= max_vector_ndim:
            key = np.dtype(leaf.dtype).str
            slots.append(Slot(True, dtypes.index(key), offsets[key], tuple(leaf.shape)))
            pieces[key].append(jnp.ravel(leaf))
            offsets[key] += leaf.size
        else:
            slots.append(Slot(False, len(matrices)))
            matrices.append(leaf)
    buffers = tuple(jnp.concatenate(pieces[d]) for d in dtypes)
    return PackedTree(tuple(matrices), buffers, treedef, tuple(slots))
