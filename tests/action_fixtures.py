"""Shared action-test fixtures: hypothesis strategies (float32) and a stats.json built from random data."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vla_jax.actions.codec import compact_actions, fit_pca
from vla_jax.actions.normalize import NormStats
from vla_jax.actions.rotation import quat_mul, rotvec_to_quat

# Jitted once per shape: op-by-op (eager) execution compiles every primitive separately, which
# costs seconds per test on the 2-core CI machine.
jit_encode = jax.jit(lambda codec, raw, state: codec.encode(raw, state))
jit_decode = jax.jit(lambda codec, actions, state: codec.decode(actions, state))

# Modest example counts: the whole project's suite has to run in minutes on 2 cores.
SETTINGS = dict(max_examples=40, deadline=None)

_finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@st.composite
def unit_quaternions(draw, batch=(8,)):
    """Unit quaternions `[*batch, 4]` (w, x, y, z); rows with tiny norm are replaced by an axis quaternion."""
    q = draw(hnp.arrays(np.float64, (*batch, 4), elements=_finite))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    fallback = np.zeros_like(q)
    fallback[..., draw(st.integers(0, 3))] = 1.0
    q = np.where(norm > 1e-3, q / np.maximum(norm, 1e-3), fallback)
    return q.astype(np.float32)


def rotation_vectors(batch=(8,), max_angle=np.pi - 1e-2):
    """Rotation vectors `[*batch, 3]` of norm at most `max_angle` (away from the +-pi ambiguity)."""
    return hnp.arrays(np.float64, (*batch, 3), elements=_finite).map(
        lambda v: (v * (max_angle / np.sqrt(3.0))).astype(np.float32)
    )


@st.composite
def raw_vectors(draw, batch=(8,)):
    """Raw 23-D vectors `[*batch, 23]`: position (m), unit quaternion, 16 joint angles (rad)."""
    position = draw(hnp.arrays(np.float32, (*batch, 3), elements=_finite))
    joints = draw(hnp.arrays(np.float32, (*batch, 16), elements=_finite))
    return np.concatenate([position, draw(unit_quaternions(batch)), 1.5 * joints], axis=-1)


def make_stats(n_frames=400, seed=0):
    """A stats.json dict as the data pipeline writes it, from random-walk states and actions."""
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n_frames, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    # Joints on a 3-D subspace plus small noise, so the PCA spectrum falls off like a real hand's.
    joints = rng.normal(size=(n_frames, 3)) @ rng.normal(size=(3, 16)) + 0.01 * rng.normal(size=(n_frames, 16))
    states = np.concatenate([rng.normal(size=(n_frames, 3)), quats, joints], axis=-1).astype(np.float32)
    deltas = rng.normal(scale=0.05, size=(n_frames, 3)).astype(np.float32)
    actions = np.array(states)
    actions[:, 0:3] += deltas
    actions[:, 3:7] = jax.jit(lambda q, v: quat_mul(q, rotvec_to_quat(v)))(states[:, 3:7], 0.1 * deltas)
    pca = fit_pca(actions[:, 7:])
    compact = np.asarray(jax.jit(compact_actions)(actions, states, pca))
    return {
        "version": 1,
        "raw_action": NormStats.compute(actions).to_json(),
        "compact_action": NormStats.compute(compact).to_json(),
        "hand_pca": pca.to_json(),
    }


STATS = make_stats()


def random_raw(rng, shape):
    """Raw 23-D vectors: normal positions and joints, uniformly random unit quaternions."""
    quats = rng.normal(size=(*shape, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    return np.concatenate([rng.normal(size=(*shape, 3)), quats, rng.normal(size=(*shape, 16))], -1).astype(np.float32)
