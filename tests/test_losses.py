"""Losses: masked means, the directional loss (both variants) and the hand auxiliary loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vla_jax.losses import directional_loss, hand_aux_loss, l1_loss, l2_loss, masked_mean


def test_directional_loss_closed_form_from_the_issue():
    pred, target = jnp.array([3.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0])
    # corrected: e = (2, 1, 0): |e_par| = 2, |e_perp| = 1. literal: |x_par| = 3, |x_perp| = 1.
    np.testing.assert_allclose(directional_loss(pred, target, r=0.5), 0.5 * 2 / 1.5 + 1, rtol=1e-6)
    np.testing.assert_allclose(directional_loss(pred, target, r=0.5, variant="literal"), 0.5 * 3 / 1.5 + 1, rtol=1e-6)


def test_directional_loss_minimisers_show_why_the_literal_form_is_wrong():
    target = jnp.array([0.0, 2.0, 0.0])
    np.testing.assert_allclose(directional_loss(target, target, r=0.5), 0.0, atol=1e-7)
    np.testing.assert_allclose(directional_loss(target, target, r=0.5, variant="literal"), 0.5 * 2 / 2.5, rtol=1e-6)
    np.testing.assert_allclose(directional_loss(jnp.zeros(3), target, r=0.5, variant="literal"), 0.0, atol=1e-7)


def test_directional_loss_weights_along_and_across_the_target():
    target = jnp.array([4.0, 0.0, 0.0])
    along, across = jnp.array([5.0, 0.0, 0.0]), jnp.array([4.0, 1.0, 0.0])
    np.testing.assert_allclose(directional_loss(along, target, r=0.1), 0.1 / 4.1, rtol=1e-6)
    np.testing.assert_allclose(directional_loss(across, target, r=0.1), 1.0, rtol=1e-6)
    # |y| << r: weight r / (|y| + r) -> 1, the loss tends to |e_par| + |e_perp|.
    tiny = jnp.array([1e-6, 0.0, 0.0])
    np.testing.assert_allclose(directional_loss(jnp.array([0.3, 0.4, 0.0]), tiny, r=0.1), 0.7, rtol=1e-4)


def test_directional_loss_at_zero_target_is_the_error_norm():
    pred = jnp.array([3.0, 4.0, 0.0])
    for variant in ("corrected", "literal"):
        np.testing.assert_allclose(directional_loss(pred, jnp.zeros(3), variant=variant), 5.0, rtol=1e-6)


@pytest.mark.parametrize("variant", ["corrected", "literal"])
def test_directional_loss_gradients_are_finite_at_singular_points(variant):
    loss_grad = jax.jit(jax.grad(lambda p, t: directional_loss(p, t, r=0.1, variant=variant), argnums=(0, 1)))
    points = [
        (jnp.zeros(3), jnp.zeros(3)),
        (jnp.array([1.0, 2.0, 3.0]), jnp.zeros(3)),
        (jnp.array([1.0, 2.0, 3.0]), jnp.array([1.0, 2.0, 3.0])),
        (jnp.array([2.0, 4.0, 6.0]), jnp.array([1.0, 2.0, 3.0])),
        (jnp.zeros(3), jnp.array([1.0, 0.0, 0.0])),
    ]
    for pred, target in points:
        grads = loss_grad(pred, target)
        assert all(np.all(np.isfinite(np.asarray(g))) for g in grads), (pred, target, grads)
    # Closed form: a purely perpendicular error e = (0, 1, 0) has d|e_perp|/dpred = (0, 1, 0).
    if variant == "corrected":
        g_pred, _ = loss_grad(jnp.array([1.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0]))
        np.testing.assert_allclose(g_pred, [0.0, 1.0, 0.0], atol=1e-6)


def test_directional_loss_batches_masks_and_vmaps():
    rng = np.random.default_rng(0)
    pred, target = rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 3))
    mask = np.array([[True] * 5, [True, True, False, False, False]])
    per_vector = np.array([[directional_loss(pred[b, k], target[b, k]) for k in range(5)] for b in range(2)])
    np.testing.assert_allclose(directional_loss(pred, target, mask=mask), per_vector[mask].mean(), rtol=1e-5)
    vmapped = jax.vmap(jax.vmap(directional_loss))(pred, target)
    np.testing.assert_allclose(vmapped, per_vector, rtol=1e-5)
    with pytest.raises(ValueError, match="variant must be one of"):
        directional_loss(pred, target, variant="printed")


def test_l1_l2_masked_means_closed_form():
    pred = jnp.array([[[1.0, 2.0], [3.0, 5.0], [100.0, 100.0]]])  # [B=1, K=3, A=2]
    target = jnp.zeros((1, 3, 2))
    mask = jnp.array([[True, True, False]])
    np.testing.assert_allclose(l1_loss(pred, target, mask), (1 + 2 + 3 + 5) / 4)
    np.testing.assert_allclose(l2_loss(pred, target, mask), (1 + 4 + 9 + 25) / 4)
    np.testing.assert_allclose(l1_loss(pred[:, :2], target[:, :2]), (1 + 2 + 3 + 5) / 4)
    np.testing.assert_allclose(masked_mean(pred, jnp.zeros((1, 3), bool)), 0.0)
    with pytest.raises(ValueError, match="must be a prefix"):
        l1_loss(pred, target, jnp.ones((3,), bool))


def test_hand_aux_loss_closed_form():
    pred_kp = jnp.zeros((2, 2, 21, 2))
    true_kp = jnp.zeros((2, 2, 21, 2)).at[0, 0].set(0.5).at[1, 1].set(7.0)
    visible = jnp.array([[True, False], [True, False]])  # the camera with the 7.0 error is not visible
    logits = jnp.array([[0.0, 0.0], [5.0, -5.0]])
    true_target = jnp.array([0, -1])  # the second example's target is unknown: masked out
    terms = hand_aux_loss(pred_kp, true_kp, visible, logits, true_target)
    np.testing.assert_allclose(terms["keypoints"], 0.25 / 2, rtol=1e-6)  # one of two visible views has error 0.5
    np.testing.assert_allclose(terms["target"], 0.25, rtol=1e-6)  # softmax (0.5, 0.5) vs one-hot (1, 0)
    np.testing.assert_allclose(terms["total"], 0.125 + 0.25, rtol=1e-6)
    ce = hand_aux_loss(pred_kp, true_kp, visible, logits, true_target, target_loss="ce")
    np.testing.assert_allclose(ce["target"], np.log(2.0), rtol=1e-6)


def test_hand_aux_loss_jits_and_has_finite_gradients_with_nothing_labelled():
    args = (jnp.zeros((2, 4, 21, 2)), jnp.ones((2, 4, 21, 2)), jnp.zeros((2, 4), bool), jnp.zeros((2, 2)), jnp.array([-1, -1]))
    for target_loss in ("l2", "ce"):
        fn = jax.jit(lambda kp, logits: hand_aux_loss(kp, *args[1:3], logits, args[4], target_loss)["total"])
        np.testing.assert_allclose(fn(args[0], args[3]), 0.0)
        grads = jax.grad(fn, argnums=(0, 1))(args[0], args[3])
        assert all(np.all(np.asarray(g) == 0) for g in grads)
