"""Training losses: masked L1 / L2, the directional loss, and the hand head's auxiliary loss.

All are pure JAX, jit/vmap/grad-safe, and reduce to scalars by a masked mean. A `mask` is boolean
and covers the *leading* dimensions of the per-element values (e.g. `action_mask [B, K]` for
actions `[B, K, A]`); entries where it is false do not count, and an all-false mask gives 0.
Letters: B batch, K action chunk, A action dim, N cameras, P = 21 keypoints.
"""

import jax
import jax.numpy as jnp

from vla_jax.numerics import safe_norm, safe_normalize

DIRECTIONAL_VARIANTS = ("corrected", "literal")
TARGET_LOSSES = ("l2", "ce")


def masked_mean(values, mask=None):
    """Mean of `values` over the entries where `mask` (a prefix of `values.shape`) is true."""
    if mask is None:
        return jnp.mean(values)
    if tuple(mask.shape) != tuple(values.shape[: mask.ndim]):
        raise ValueError(f"mask shape {tuple(mask.shape)} must be a prefix of the values' shape {tuple(values.shape)}")
    weights = jnp.broadcast_to(mask.reshape(mask.shape + (1,) * (values.ndim - mask.ndim)), values.shape)
    weights = weights.astype(values.dtype)
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def l1_loss(pred, target, mask=None):
    """Mean absolute error (OFT's action loss), masked over leading dims, e.g. `[B, K]` of `[B, K, A]`."""
    return masked_mean(jnp.abs(pred - target), mask)


def l2_loss(pred, target, mask=None):
    """Mean squared error, masked over leading dims."""
    return masked_mean(jnp.square(pred - target), mask)


def directional_loss(pred, target, r=0.1, variant="corrected", mask=None):
    """Directional loss on vectors along the last axis (`[..., 3]`), masked mean over the rest.

    Apply it to the 3-D delta position and to the 3-D rotation vector separately. With `u` the unit
    vector along the target `y` and a vector `v` split into `v_par = (v . u) u`, `v_perp = v - v_par`:

    - `variant="corrected"` (default, ours): `v = e = pred - y`, the error, so
      `L = r |e_par| / (|y| + r) + |e_perp|`. An error along the true motion is down-weighted by
      `r / (|y| + r)` (strongly when `|y| >> r`), an error across it counts in full, and `L = 0`
      exactly when `pred = y`.
    - `variant="literal"`: the paper's printed form on the prediction itself, `v = x = pred`:
      `L = r |x_par| / (|y| + r) + |x_perp|`. *Departure from the paper's intent*: as printed this is
      minimised by `pred = 0`, not by `pred = y`; it is kept so the paper's ablation can be re-run.

    Where `y = 0` the parallel direction is undefined: we define `v_par = 0` and `v_perp = v`, so the
    loss is `|v|`. Norms use the double-where trick, so gradients are finite everywhere (including
    `pred = y` and `y = 0`).
    """
    if variant not in DIRECTIONAL_VARIANTS:
        raise ValueError(f"directional_loss: variant must be one of {DIRECTIONAL_VARIANTS}, got {variant!r}")
    if isinstance(r, (int, float)) and r <= 0:
        raise ValueError(f"directional_loss: r must be positive, got {r}")
    direction, target_norm = safe_normalize(target)
    v = pred - target if variant == "corrected" else pred
    parallel = jnp.sum(v * direction, axis=-1)  # signed length along the target; 0 where y = 0
    perpendicular = v - parallel[..., None] * direction
    # safe_norm of the 1-D parallel part is |parallel| with subgradient 0 at 0 (jnp.abs would give 1).
    per_vector = r * safe_norm(parallel[..., None]) / (target_norm + r) + safe_norm(perpendicular)
    return masked_mean(per_vector, mask)


def hand_aux_loss(pred_keypoints, true_keypoints, visible, pred_target_logits, true_target, target_loss="l2"):
    """The hand head's auxiliary loss (paper, "Auxiliary Loss"): named terms, each a scalar.

    pred_keypoints, true_keypoints `[B, N, 21, 2]` (normalised image coordinates), visible `[B, N]`
    bool (the hand is labelled in that camera), pred_target_logits `[B, C]` (C = 2 cubes),
    true_target `[B]` int (-1 = unknown, masked out).

    - "keypoints": mean squared error over the visible cameras' keypoint coordinates.
    - "target": with `target_loss="l2"` (the paper's L2 on the label), the mean squared error
      between `softmax(logits)` and the one-hot target (the Brier score: the L2 distance of the
      predicted class distribution, bounded, so it cannot dominate the keypoint term);
      with `"ce"`, softmax cross-entropy.
    - "total": keypoints + target (weighting against the action loss is the trainer's choice).
    """
    if target_loss not in TARGET_LOSSES:
        raise ValueError(f"hand_aux_loss: target_loss must be one of {TARGET_LOSSES}, got {target_loss!r}")
    keypoints = l2_loss(pred_keypoints, true_keypoints, visible)
    known = true_target >= 0
    one_hot = jax.nn.one_hot(jnp.maximum(true_target, 0), pred_target_logits.shape[-1], dtype=pred_target_logits.dtype)
    if target_loss == "l2":
        target = l2_loss(jax.nn.softmax(pred_target_logits, axis=-1), one_hot, known)
    else:
        nll = -jnp.sum(one_hot * jax.nn.log_softmax(pred_target_logits, axis=-1), axis=-1)
        target = masked_mean(nll, known)
    return {"keypoints": keypoints, "target": target, "total": keypoints + target}
