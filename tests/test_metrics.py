"""Metrics: raw-space errors after decoding, compact-space errors, the codec-level wrapper, and the
hand head's readings."""

import jax
import jax.numpy as jnp
import numpy as np

from tests.action_fixtures import STATS, jit_encode, random_raw
from vla_jax.actions.codec import ActionCodec
from vla_jax.eval.metrics import action_metrics, compact_errors, hand_head_sums, raw_action_errors, ratios

C45 = np.cos(np.pi / 4)


def test_raw_action_errors_closed_form():
    true = np.zeros((1, 3, 23), np.float32)
    true[..., 3] = 1.0  # identity rotation
    pred = np.array(true)
    pred[0, 0, 0:3] = [3.0, 4.0, 0.0]  # 5 m off
    pred[0, 1, 3:7] = [C45, 0.0, 0.0, C45]  # 90 degrees about z
    pred[0, 0, 3:7] = [-1.0, 0.0, 0.0, 0.0]  # -identity: the same rotation
    pred[0, 1, 7:] = 0.3
    pred[0, 2] = 1e3  # masked-out step
    errors = raw_action_errors(pred, true, np.array([[True, True, False]]))
    np.testing.assert_allclose(errors["position_m"], 5.0 / 2, rtol=1e-6)
    np.testing.assert_allclose(errors["rotation_rad"], (np.pi / 2) / 2, rtol=1e-6)
    np.testing.assert_allclose(errors["joints_rad"], 0.3 / 2, rtol=1e-6)


def test_compact_errors_closed_form():
    pred = jnp.array([[1.0, -2.0, 0.0, 4.0]])
    errors = compact_errors(pred, jnp.zeros((1, 4)), n_pca=2)
    np.testing.assert_allclose(errors["l1"], 7 / 4)
    np.testing.assert_allclose(errors["l2"], 21 / 4)
    np.testing.assert_allclose(errors["pca_l1"], 2.0)
    assert "pca_l1" not in compact_errors(pred, jnp.zeros((1, 4)))


def test_action_metrics_of_a_perfect_prediction_show_only_the_pca_truncation():
    rng = np.random.default_rng(0)
    state, raw = random_raw(rng, (3,)), random_raw(rng, (3, 16))
    raw[..., 0:3] = state[:, None, 0:3] + 0.05 * rng.normal(size=(3, 16, 3))
    codec = ActionCodec.from_stats(STATS, "compact", n_components=4)
    metrics = jax.jit(action_metrics)(codec, jit_encode(codec, raw, state), raw, state)
    np.testing.assert_allclose([metrics[k] for k in ("l1", "l2", "pca_l1")], 0.0, atol=1e-5)  # jit vs jit rounding
    np.testing.assert_allclose(metrics["position_m"], 0.0, atol=1e-5)
    np.testing.assert_allclose(metrics["rotation_rad"], 0.0, atol=1e-5)
    # The joints error is the 4-component reconstruction error, computed here in float64.
    joints = raw[..., 7:].astype(np.float64)
    components, mean = np.asarray(codec.pca.components, np.float64), np.asarray(codec.pca.mean, np.float64)
    truncation = np.abs((joints - mean) @ components.T @ components + mean - joints).mean()
    assert truncation > 0.1  # random joints lie far off the 4-D subspace
    np.testing.assert_allclose(metrics["joints_rad"], truncation, rtol=1e-4)


def test_hand_head_readings_in_pixels_per_camera_and_target_accuracy():
    true = np.full((3, 2, 21, 2), 0.5, np.float32)
    pred = np.array(true)
    pred[0, 0, :, 0] += 3 / 64  # row 0, camera "front": every keypoint 3 px right on a 64 px image
    pred[0, 1, :, :] += np.array([3, 4]) / 64  # row 0, camera "top": 5 px
    pred[1, 0, :10, 1] += 21 / 64  # row 1, "front": 10 of 21 keypoints 21 px down, mean 10 px
    visible = np.array([[True, True], [True, False], [False, True]])
    logits = np.array([[2.0, 0.0], [0.0, 1.0], [0.0, 1.0]], np.float32)
    target = np.array([0, 0, -1])  # right, wrong, unknown
    weight = np.array([1.0, 1.0, 0.0])  # row 2 is evaluation filler
    sums = hand_head_sums(jnp.asarray(pred), jnp.asarray(true), jnp.asarray(visible), jnp.asarray(logits),
                          jnp.asarray(target), ("front", "top"), 64, jnp.asarray(weight))
    values = {k: float(v) for k, v in ratios(sums).items()}
    np.testing.assert_allclose([values["keypoint_error_px_front"], values["keypoint_error_px_top"],
                                values["keypoint_error_px"], values["target_accuracy"]],
                               [(3 + 10) / 2, 5.0, (3 + 5 + 10) / 3, 0.5], rtol=1e-5)
    assert [float(c) for _, c in (sums["keypoint_error_px_front"], sums["keypoint_error_px_top"])] == [2.0, 1.0]
    nothing = ratios(hand_head_sums(jnp.asarray(pred), jnp.asarray(true), jnp.zeros((3, 2), bool), jnp.asarray(logits),
                                    jnp.full(3, -1), ("front", "top"), 64))
    assert all(np.isnan(float(v)) for v in nothing.values())  # not measured, rather than a perfect 0
