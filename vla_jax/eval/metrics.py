"""Offline metrics: the actions, in the raw action space and in the model's (compact) action
space, and the hand head's two readings (keypoints in pixels per camera, the target cube).

Raw-space errors are measured after decoding, against the *recorded* raw actions, so arms with
and without post-processing compare on one scale (and the compact arm pays for its PCA
reconstruction error). Compact-space errors are in the codec's normalised space, the space the
loss sees. Every value is a masked mean (see `vla_jax.losses.masked_mean`), a scalar, jit-safe.
Letters: B batch, K action chunk, A action dim, N cameras, P = 21 keypoints, C cubes.
"""

import jax.numpy as jnp

from vla_jax.actions.codec import ActionCodec
from vla_jax.actions.rotation import quat_angle_between
from vla_jax.losses import masked_mean
from vla_jax.numerics import safe_norm
from vla_jax.rig import JOINTS, POSITION, QUATERNION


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


def hand_head_sums(pred_keypoints, true_keypoints, visible, target_logits, target_cube, cameras, image_size,
                   weight=None):
    """The hand head's two readings as `{name: (sum, count)}`, so batches and devices add exactly.

    pred_keypoints, true_keypoints `[B, N, P, 2]` in normalised image coordinates, visible `[B, N]`,
    target_logits `[B, C]`, target_cube `[B]` (-1 unknown), `cameras` the N names, `image_size`
    the recorded images' side in pixels (square), weight `[B]` (rows of weight 0 count nothing).

    - "keypoint_error_px_<camera>": the mean over the 21 keypoints of the 2-D distance in pixels,
      over the rows where the hand is visible in that camera;
    - "keypoint_error_px": the same over every visible (row, camera);
    - "target_accuracy": the fraction of rows with a known target whose arg-max class is it.
    """
    rows = jnp.ones(target_cube.shape, jnp.float32) if weight is None else weight.astype(jnp.float32)
    seen = visible.astype(jnp.float32) * rows[:, None]
    pixels = image_size * jnp.mean(safe_norm(pred_keypoints - true_keypoints), axis=-1)  # [B, N]
    sums = {f"keypoint_error_px_{camera}": (jnp.sum(pixels[:, n] * seen[:, n]), jnp.sum(seen[:, n]))
            for n, camera in enumerate(cameras)}
    sums["keypoint_error_px"] = (jnp.sum(pixels * seen), jnp.sum(seen))
    known = (target_cube >= 0).astype(jnp.float32) * rows
    correct = (jnp.argmax(target_logits, axis=-1) == target_cube).astype(jnp.float32)
    sums["target_accuracy"] = (jnp.sum(correct * known), jnp.sum(known))
    return sums


def ratios(sums):
    """`{name: sum / count}` of `hand_head_sums`; NaN where nothing counted (not measured, not 0)."""
    return {name: jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan) for name, (total, count) in sums.items()}
