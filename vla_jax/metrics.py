"""Offline action metrics, in the raw action space and in the model's (compact) action space.

Raw-space errors are measured after decoding, against the *recorded* raw actions, so arms with
and without post-processing compare on one scale (and the compact arm pays for its PCA
reconstruction error). Compact-space errors are in the codec's normalised space, the space the
loss sees. Every value is a masked mean (see `vla_jax.losses.masked_mean`), a scalar, jit-safe.
Letters: B batch, K action chunk, A action dim.
"""

import jax.numpy as jnp

from vla_jax.actions.codec import JOINTS, POSITION, QUATERNION, ActionCodec
from vla_jax.actions.rotation import quat_angle_between
from vla_jax.losses import masked_mean
from vla_jax.numerics import safe_norm


def raw_action_errors(pred_raw, true_raw, mask=None):
    """Errors between raw actions `[..., 23]`, mask over the leading dims (e.g. `[B, K]`).

    - "position_m": mean Euclidean distance of the end-effector positions (metres);
    - "rotation_rad": mean geodesic angle between the rotations (radians, in [0, pi], sign-invariant);
    - "joints_rad": mean absolute hand-joint error (radians, averaged over the 16 joints).
    """
    position = safe_norm(pred_raw[..., POSITION] - true_raw[..., POSITION])
    rotation = quat_angle_between(pred_raw[..., QUATERNION], true_raw[..., QUATERNION])
    joints = jnp.mean(jnp.abs(pred_raw[..., JOINTS] - true_raw[..., JOINTS]), axis=-1)
    return {
        "position_m": masked_mean(position, mask),
        "rotation_rad": masked_mean(rotation, mask),
        "joints_rad": masked_mean(joints, mask),
    }


def compact_errors(pred, true, mask=None, n_pca=0):
    """Errors between model-space actions `[..., A]` whose last `n_pca` dims are PCA coordinates.

    - "l1": mean absolute error over all A dims; "l2": mean squared error over all A dims;
    - "pca_l1": mean absolute error over the PCA dims only (present when `n_pca > 0`).
    """
    error = pred - true
    errors = {"l1": masked_mean(jnp.abs(error), mask), "l2": masked_mean(jnp.square(error), mask)}
    if n_pca > 0:
        errors["pca_l1"] = masked_mean(jnp.abs(error[..., -n_pca:]), mask)
    return errors


def action_metrics(codec: ActionCodec, pred_actions, raw_actions, state, mask=None):
    """All metrics of a predicted chunk against the recorded one, in one flat dict.

    pred_actions `[B, K, A]` (the model's normalised output), raw_actions `[B, K, 23]` (recorded),
    state `[B, 23]` (the codec's reference), mask `[B, K]`. Keys: those of `raw_action_errors` (on
    `codec.decode(pred_actions)`) and of `compact_errors` (against `codec.encode(raw_actions)`).
    """
    decoded = codec.decode(pred_actions, state)
    return {
        **raw_action_errors(decoded, raw_actions, mask),
        **compact_errors(pred_actions, codec.encode(raw_actions, state), mask, codec.n_pca),
    }
