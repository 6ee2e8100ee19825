"""The chunk broker: open-loop playback and ACT temporal ensembling against hand-computed means."""

import numpy as np
import pytest

from vla_jax.control.chunking import ChunkBroker, ChunkingConfig, ensemble_weights

K, A = 4, 23


def _unit_quat_chunk(rng, n_worlds):
    chunk = rng.normal(size=(n_worlds, K, A))
    chunk[..., 3:7] /= np.linalg.norm(chunk[..., 3:7], axis=-1, keepdims=True)
    return chunk.astype(np.float32)


def test_open_loop_plays_each_chunk_then_asks_again():
    broker = ChunkBroker(ChunkingConfig(mode="open_loop", execute_steps=3), n_worlds=2, chunk_size=K, action_dim=A)
    rng = np.random.default_rng(0)
    chunks = {}
    for t in range(7):
        if broker.needs_chunk(t):
            chunks[t] = _unit_quat_chunk(rng, 2)
            broker.add_chunk(t, chunks[t])
        issued = max(s for s in chunks if s <= t)
        np.testing.assert_array_equal(broker.action(t), chunks[issued][:, t - issued])
    assert sorted(chunks) == [0, 3, 6]


def test_ensembling_identical_chunks_returns_that_chunk():
    rng = np.random.default_rng(1)
    chunk = _unit_quat_chunk(rng, 3)
    broker = ChunkBroker(ChunkingConfig(mode="ensemble", ensemble_decay=0.5), n_worlds=3, chunk_size=K, action_dim=A)
    # a constant trajectory: every chunk predicts the same action for the same absolute step,
    # so chunk issued at t is chunk_for(t) = base[t : t + K].
    base = np.concatenate([chunk, chunk], axis=1)  # [W, 2K, A]
    for t in range(K):
        broker.add_chunk(t, base[:, t : t + K])
        np.testing.assert_allclose(broker.action(t), base[:, t], rtol=1e-6, atol=1e-6)


def test_two_chunks_give_the_hand_computed_weighted_mean():
    m = 0.3
    broker = ChunkBroker(ChunkingConfig(mode="ensemble", ensemble_decay=m), 1, K, 2, quat_slice=None)
    old = np.array([[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]]])
    new = np.array([[[10.0, 20.0], [30.0, 40.0], [50.0, 60.0], [70.0, 80.0]]])
    broker.add_chunk(0, old)
    broker.add_chunk(2, new)
    # step 3: the old chunk's index 3 (oldest, weight 1) and the new chunk's index 1 (weight e^-m)
    w_new = np.exp(-m)
    expected = (np.array([7.0, 8.0]) + w_new * np.array([30.0, 40.0])) / (1.0 + w_new)
    np.testing.assert_allclose(broker.action(3)[0], expected, rtol=1e-6)
    # step 4: the old chunk no longer covers it, only the new one counts.
    np.testing.assert_allclose(broker.action(4)[0], [50.0, 60.0])
    np.testing.assert_allclose(ensemble_weights(2, m), [1 / (1 + w_new), w_new / (1 + w_new)])


def test_quaternions_are_sign_aligned_and_renormalised():
    broker = ChunkBroker(ChunkingConfig(mode="ensemble", ensemble_decay=0.0), 1, K, A)
    q = np.array([0.5, 0.5, 0.5, 0.5])
    first = np.zeros((1, K, A))
    first[..., 3:7] = q
    second = first.copy()
    second[..., 3:7] = -q  # the same rotation with the other sign
    second[..., 0] = 2.0
    broker.add_chunk(0, first)
    broker.add_chunk(1, second)
    action = broker.action(1)[0]
    np.testing.assert_allclose(action[3:7], q, atol=1e-7)
    assert action[0] == pytest.approx(1.0)  # equal weights (m = 0): mean of 0 and 2


def test_bad_chunks_and_gaps_are_rejected():
    broker = ChunkBroker(ChunkingConfig(), 1, K, A)
    with pytest.raises(ValueError, match="shape"):
        broker.add_chunk(0, np.zeros((1, K + 1, A)))
    with pytest.raises(ValueError, match="NaN"):
        broker.add_chunk(0, np.full((1, K, A), np.nan))
    with pytest.raises(RuntimeError, match="no chunk covers step 0"):
        broker.action(0)
    with pytest.raises(ValueError, match="cannot cover"):
        ChunkBroker(ChunkingConfig(execute_steps=K + 1), 1, K, A)
    with pytest.raises(ValueError, match="mode"):
        ChunkingConfig(mode="average")
