"""The packed parameter tree: an exact round trip, fewer buffers, and usable as a jit argument."""

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.inference.packing import PackedTree, pack


def _tree():
    rng = np.random.default_rng(0)
    return {"dense": {"kernel": jnp.asarray(rng.normal(size=(3, 4)), jnp.bfloat16),
                      "bias": jnp.asarray(rng.normal(size=4), jnp.bfloat16)},
            "norm": {"scale": jnp.asarray(rng.normal(size=4), jnp.bfloat16)},
            "step": jnp.asarray(7, jnp.int32),
            "table": jnp.asarray(rng.normal(size=(2, 2, 2)), jnp.float32),
            "gate": jnp.asarray(rng.normal(size=5), jnp.float32)}


def test_unpack_returns_the_tree_leaf_for_leaf():
    tree = _tree()
    packed = pack(tree)
    restored = packed.unpack()
    assert jax.tree.structure(restored) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(tree)):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


def test_vectors_share_one_buffer_per_dtype():
    packed = pack(_tree())
    # bfloat16 bias + scale, float32 gate, int32 scalar: three buffers; the two matrices stay apart.
    assert len(packed.buffers) == 3 and len(packed.matrices) == 2
    assert sorted(b.size for b in packed.buffers) == [1, 5, 8]
    assert len(jax.tree.leaves(packed)) == 5


def test_packed_tree_is_a_jit_argument_with_a_static_layout():
    tree = _tree()
    traces = []

    @jax.jit
    def total(packed: PackedTree):
        traces.append(1)
        unpacked = packed.unpack()
        return jnp.sum(unpacked["dense"]["kernel"].astype(jnp.float32) @ unpacked["dense"]["bias"].astype(jnp.float32)) \
            + jnp.sum(unpacked["gate"]) * unpacked["step"]

    first = total(pack(tree))
    doubled = jax.tree.map(lambda x: x * 2, tree)
    second = total(pack(doubled))
    assert len(traces) == 1  # same layout: one compiled program for new values
    k, b = np.asarray(tree["dense"]["kernel"], np.float32), np.asarray(tree["dense"]["bias"], np.float32)
    expected = np.sum(k @ b) + np.sum(np.asarray(tree["gate"])) * 7
    np.testing.assert_allclose(float(first), expected, rtol=2e-2)
    # kernel x bias scales by 4, the gate term by 2 x 2.
    np.testing.assert_allclose(float(second), 4 * expected, rtol=2e-2)
