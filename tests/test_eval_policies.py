"""Evaluation policies that need no simulator: the mean-action baseline against its closed form,
hold still, and three overlapping chunks through the broker (the case the serve tests leave out)."""

import numpy as np
import pytest

from tests.action_fixtures import make_stats
from vla_jax.actions.codec import PCA
from vla_jax.actions.rotation import quat_mul, rotvec_to_quat
from vla_jax.control.chunking import ChunkBroker, ChunkingConfig
from vla_jax.eval.policies import HoldStillPolicy, MeanActionPolicy


def _proprio(n_worlds, seed=0):
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(n_worlds, 23)).astype(np.float32)
    state[:, 3:7] /= np.linalg.norm(state[:, 3:7], axis=-1, keepdims=True)
    return state


def test_mean_action_is_the_mean_compact_action_applied_to_the_state():
    stats = make_stats()
    policy = MeanActionPolicy(stats, chunk=3, n_components=4, normalization="bounds")
    state = _proprio(2)
    chunk = policy({"proprio": state[:, None]})
    assert chunk.shape == (2, 3, 23) and chunk.dtype == np.float32
    mean = np.asarray(stats["compact_action"]["mean"][:10])
    pca = PCA.from_json(stats["hand_pca"]).top(4)
    for w in range(2):
        want_quat = np.asarray(quat_mul(state[w, 3:7], rotvec_to_quat(mean[3:6])))
        want = np.concatenate([state[w, :3] + mean[:3], want_quat, np.asarray(pca.mean + mean[6:] @ pca.components)])
        for k in range(3):  # the same motion relative to the current state at every chunk step
            np.testing.assert_allclose(chunk[w, k], want, atol=2e-5)


def test_hold_still_commands_the_current_state():
    state = _proprio(3)
    history = np.stack([state - 1.0, state], axis=1)  # [W, H=2, 23], oldest first
    chunk = HoldStillPolicy(chunk=4)({"proprio": history})
    np.testing.assert_array_equal(chunk, np.repeat(state[:, None], 4, axis=1))


def test_three_overlapping_chunks_give_the_hand_computed_weighted_mean():
    m, k = 0.4, 3
    broker = ChunkBroker(ChunkingConfig(mode="ensemble", ensemble_decay=m), 1, k, 1, quat_slice=None)
    chunks = [np.array([[[1.0], [2.0], [3.0]]]), np.array([[[10.0], [20.0], [30.0]]]), np.array([[[100.0], [200.0], [300.0]]])]
    for t, chunk in enumerate(chunks):
        broker.add_chunk(t, chunk)
    # step 2: oldest chunk's index 2 (w = 1), middle's index 1 (w = e^-m), newest's index 0 (w = e^-2m)
    w = np.exp(-m * np.arange(3))
    assert broker.action(2)[0, 0] == pytest.approx((3.0 + 20.0 * w[1] + 100.0 * w[2]) / w.sum(), rel=1e-6)
    # step 3: the oldest chunk has run out; the remaining two are re-indexed oldest first.
    assert broker.action(3)[0, 0] == pytest.approx((30.0 + 200.0 * w[1]) / (1 + w[1]), rel=1e-6)
