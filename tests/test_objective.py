"""The composite loss: the directional arms add one term to the L1, on the physical pose deltas.

A hand-built compact codec (A = 7: delta pos, rotvec, one PCA coordinate) with known normaliser
locations and scales; the locations are non-zero, so zero motion is not the zero vector in the
normalised space the model predicts in, and the expected values below are worked by hand.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from vla_jax.actions.codec import PCA, ActionCodec
from vla_jax.actions.normalize import NormStats, normalize
from vla_jax.train.objective import LossConfig, action_loss, composite_loss

LOC = np.array([0.01, 0.0, -0.01, 0.0, 0.05, 0.0, 0.3], np.float32)
SCALE = np.array([0.02, 0.02, 0.02, 0.1, 0.1, 0.1, 2.0], np.float32)  # metres, radians, PCA units


def _codec() -> ActionCodec:
    stats = NormStats(mean=jnp.asarray(LOC), std=jnp.asarray(SCALE), q01=jnp.asarray(LOC - SCALE),
                      q99=jnp.asarray(LOC + SCALE), min=jnp.asarray(LOC - SCALE), max=jnp.asarray(LOC + SCALE))
    pca = PCA(mean=jnp.zeros(16), components=jnp.eye(16)[:1], explained_variance_ratio=jnp.full(16, 1 / 16))
    return ActionCodec("compact", "bounds", False, stats, pca)


def _normalised(physical):
    codec = _codec()
    return normalize(jnp.asarray(physical, jnp.float32)[None, None], codec.stats, codec.normalization)  # [1, 1, 7]


# Target: 2 cm along x, no rotation, hand coordinate 1. Prediction: 6 cm along x and 2 cm along
# y (in units of the 2 cm position scale: y = (1, 0, 0), x = (3, 1, 0)), 0.1 rad about z (one
# rotation unit) where the truth is no rotation, and the hand coordinate right.
TARGET = [0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
PRED = [0.06, 0.02, 0.0, 0.0, 0.0, 0.1, 1.0]
MASK = jnp.ones((1, 1), bool)
L1 = (2 + 1 + 0 + 0 + 0 + 1 + 0) / 7  # |pred - y| / scale per dimension


def test_l1_arm_is_the_l1_of_the_normalised_outputs():
    loss, terms = action_loss(_normalised(PRED), _normalised(TARGET), MASK, LossConfig(action="l1"), _codec())
    np.testing.assert_allclose(loss, L1, rtol=1e-5)
    assert set(terms) == {"action_l1"}


@pytest.mark.parametrize("action, position", [
    # corrected: e = (2, 1, 0) along y = (1, 0, 0): r |e_par| / (|y| + r) + |e_perp| = 0.5 * 2 / 1.5 + 1.
    ("l1+directional", 0.5 * 2 / 1.5 + 1),
    # literal, on x itself: |x_par| = 3, |x_perp| = 1.
    ("l1+directional_literal", 0.5 * 3 / 1.5 + 1),
])
def test_directional_arms_add_one_weighted_term_to_the_l1(action, position):
    config = LossConfig(action=action, directional_r=0.5, directional_weight=0.4)
    loss, terms = action_loss(_normalised(PRED), _normalised(TARGET), MASK, config, _codec())
    rotation = 1.0  # the true rotation is zero: the loss is |x| = |e| = one rotation unit, either form
    np.testing.assert_allclose(terms["action_l1"], L1, rtol=1e-5)
    np.testing.assert_allclose(terms["action_directional_position"], position, rtol=1e-5)
    np.testing.assert_allclose(terms["action_directional_rotation"], rotation, atol=1e-5)
    np.testing.assert_allclose(terms["action_directional"], 0.5 * (position + rotation), rtol=1e-5)
    np.testing.assert_allclose(loss, L1 + 0.4 * 0.5 * (position + rotation), rtol=1e-5)


def test_zero_motion_is_the_zero_vector_of_the_directional_term():
    # Rest predicted at rest: both forms are 0, although the normalised outputs are not zero
    # (the location is not zero motion), which the loss on normalised outputs would have missed.
    rest = [0.0] * 6 + [1.0]
    assert np.abs(np.asarray(_normalised(rest))[..., :6]).max() > 0.4
    for action in ("l1+directional", "l1+directional_literal"):
        _, terms = action_loss(_normalised(rest), _normalised(rest), MASK, LossConfig(action=action), _codec())
        np.testing.assert_allclose(terms["action_directional"], 0.0, atol=1e-6)


def test_the_literal_form_prefers_rest_to_the_truth_and_the_corrected_form_does_not():
    rest = [0.0] * 6 + [1.0]
    config = {a: LossConfig(action=a, directional_r=0.5) for a in ("l1+directional", "l1+directional_literal")}

    def term(action, pred):
        return float(action_loss(_normalised(pred), _normalised(TARGET), MASK, config[action], _codec())[1]["action_directional"])

    np.testing.assert_allclose(term("l1+directional", TARGET), 0.0, atol=1e-6)
    np.testing.assert_allclose(term("l1+directional", rest), 0.5 * (0.5 * 1 / 1.5), rtol=1e-5)  # e = -y
    np.testing.assert_allclose(term("l1+directional_literal", TARGET), 0.5 * (0.5 * 1 / 1.5), rtol=1e-5)  # x = y
    np.testing.assert_allclose(term("l1+directional_literal", rest), 0.0, atol=1e-6)


def test_masked_chunk_steps_do_not_count():
    pred = jnp.concatenate([_normalised(PRED), _normalised([9.0] * 7)], axis=1)  # [1, 2, 7]
    target = jnp.concatenate([_normalised(TARGET), _normalised(TARGET)], axis=1)
    mask = jnp.array([[True, False]])
    config = LossConfig(action="l1+directional", directional_r=0.5)
    loss, _ = action_loss(pred, target, mask, config, _codec())
    one, _ = action_loss(_normalised(PRED), _normalised(TARGET), MASK, config, _codec())
    np.testing.assert_allclose(loss, one, rtol=1e-6)


def test_composite_loss_adds_the_weighted_aux_terms():
    outputs = {"actions": _normalised(PRED), "hand_keypoints": jnp.full((1, 2, 21, 2), 0.5),
               "target_logits": jnp.array([[0.0, 0.0]])}
    batch = {"action_mask": MASK, "keypoints": jnp.full((1, 2, 21, 2), 0.4),
             "keypoints_visible": jnp.array([[True, False]]), "target_cube": jnp.array([1])}
    total, terms = composite_loss(outputs, _normalised(TARGET), batch, LossConfig(aux_weight=2.0), _codec())
    keypoints, target = 0.1 ** 2, 0.5 ** 2  # Brier score of (0.5, 0.5) against (0, 1): mean of 0.25, 0.25
    np.testing.assert_allclose(terms["aux_keypoints"], keypoints, rtol=1e-5)
    np.testing.assert_allclose(terms["aux_target"], target, rtol=1e-5)
    np.testing.assert_allclose(total, L1 + 2.0 * (keypoints + target), rtol=1e-5)
