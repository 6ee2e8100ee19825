"""The proprio encoding: a raw state history [..., H, 23] -> the proprio projector's input [..., H, 25].

Each frame becomes 25 numbers (`frame_features`): position and hand joints through OpenVLA's
BOUNDS_Q99 normaliser, and the orientation as the first two columns of the tool's rotation matrix,
not the quaternion: `q` and `-q` are one rotation, and the recorded tool quaternion (sign fixed by
`w >= 0`) flips sign back and forth whenever `w` is near 0, which is every downward-pointing pose
of this rig, so its components would be noise to the network.

The history then enters as the current frame and the frame-to-frame increments, each
standardised with the training split's statistics (`ProprioNorm`, computed by `fit` when the
dataset is built): row H-1 is the current frame, row i < H-1 the step from frame i to frame i+1.
This is a fixed invertible linear map of the H frames' features, so the projector can represent
exactly the functions it could before; what changes is the scale the optimiser sees. The
increments are ~100 times smaller than the frames (the wrist's yaw moves a few hundredths of a
radian per 0.1 s), so as raw inputs the motion they carry took thousands of Adam steps to be
picked up; standardised (and trained 1600 steps instead of 800), the default `ablation_film`
run's end-effector rotation error went from 99 % to 83 % (`full`) and 77 % (`+film`) of the
zero-delta baseline.

History slots the loader padded (before the episode start) repeat the first frame, so their
increments are zero: "not moving", which is what the robot was doing.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.rotation import quat_to_matrix
from vla_jax.rig import RAW_DIM

PROPRIO_FEATURES = RAW_DIM - 4 + 6  # per frame: the quaternion replaced by two matrix columns


def _vector(value: Any, where: str, size: int) -> tuple[float, ...]:
    value = np.asarray(value, np.float64).reshape(-1)
    if value.shape != (size,):
        raise ValueError(f"{where}: has shape {value.shape}, expected ({size},)")
    return tuple(float(v) for v in value)


@dataclasses.dataclass(frozen=True)
class ProprioNorm:
    """The statistics of the proprio encoding (all from the dataset's train split).

    q01, q99: per state dimension (23), for BOUNDS_Q99 on position and hand joints;
    frame_mean, frame_std: per frame feature (25), to standardise the current frame;
    step_mean, step_std: per frame feature (25), to standardise the frame-to-frame increments.
    """

    q01: tuple[float, ...]
    q99: tuple[float, ...]
    frame_mean: tuple[float, ...]
    frame_std: tuple[float, ...]
    step_mean: tuple[float, ...]
    step_std: tuple[float, ...]

    @classmethod
    def from_stats(cls, stats: Mapping[str, Any]) -> "ProprioNorm":
        """From a dataset's statistics (`vla_jax.data.stats`): its "proprio" q01/q99 and its
        "proprio_features" (written by `fit_feature_stats`)."""
        bounds, features = stats["proprio"], stats["proprio_features"]
        return cls(_vector(bounds["q01"], "stats['proprio']['q01']", RAW_DIM),
                   _vector(bounds["q99"], "stats['proprio']['q99']", RAW_DIM),
                   *(_vector(features[name], f"stats['proprio_features']['{name}']", PROPRIO_FEATURES)
                     for name in ("frame_mean", "frame_std", "step_mean", "step_std")))

    def bounds(self, proprio: jax.Array) -> jax.Array:
        """BOUNDS_Q99: x -> clip(2 (x - q01) / (q99 - q01) - 1, -1, 1), per state dimension."""
        low, high = jnp.asarray(self.q01, jnp.float32), jnp.asarray(self.q99, jnp.float32)
        scaled = 2.0 * (proprio.astype(jnp.float32) - low) / jnp.maximum(high - low, 1e-8) - 1.0
        return jnp.clip(scaled, -1.0, 1.0)


IDENTITY_PROPRIO_NORM = ProprioNorm((-1.0,) * RAW_DIM, (1.0,) * RAW_DIM,
                                    (0.0,) * PROPRIO_FEATURES, (1.0,) * PROPRIO_FEATURES,
                                    (0.0,) * PROPRIO_FEATURES, (1.0,) * PROPRIO_FEATURES)


def frame_features(proprio: jax.Array, norm: ProprioNorm) -> jax.Array:
    """Raw states `[..., 23]` -> `[..., 25]`: bounds-normalised position (3), the first two columns
    of the tool's rotation matrix (6, in [-1, 1]; continuous and equal for `q` and `-q`),
    bounds-normalised hand joints (16)."""
    scaled = norm.bounds(proprio)
    columns = quat_to_matrix(jnp.asarray(proprio)[..., 3:7].astype(jnp.float32))[..., :, :2]
    columns = jnp.swapaxes(columns, -1, -2).reshape(proprio.shape[:-1] + (6,))
    return jnp.concatenate([scaled[..., :3], columns, scaled[..., 7:]], axis=-1)


def proprio_features(proprio: jax.Array, norm: ProprioNorm) -> jax.Array:
    """Raw state history `[..., H, 23]` (oldest first) -> `[..., H, 25]`: rows 0..H-2 the
    standardised increments between consecutive frames, row H-1 the standardised current frame."""
    frames = frame_features(proprio, norm)
    current = (frames[..., -1:, :] - jnp.asarray(norm.frame_mean)) / jnp.asarray(norm.frame_std)
    steps = (jnp.diff(frames, axis=-2) - jnp.asarray(norm.step_mean)) / jnp.asarray(norm.step_std)
    return jnp.concatenate([steps, current], axis=-2)


def fit_feature_stats(episodes: Sequence[np.ndarray], q01: Sequence[float], q99: Sequence[float]) -> dict:
    """The "proprio_features" statistics of train episodes' raw states (each [T, 23], in time
    order) under the bounds (q01, q99): the frames' and the within-episode increments' per-feature
    mean and std (std + 1e-3, so a constant feature stays finite)."""
    if not episodes:
        raise ValueError("fit_feature_stats: no episodes; expected at least one [T, 23] state array")
    norm = dataclasses.replace(IDENTITY_PROPRIO_NORM, q01=tuple(map(float, q01)), q99=tuple(map(float, q99)))
    frames = [np.asarray(frame_features(np.asarray(e, np.float32), norm), np.float64) for e in episodes]
    steps = np.concatenate([np.diff(f, axis=0) for f in frames if len(f) > 1] or [np.zeros((1, PROPRIO_FEATURES))])
    frames = np.concatenate(frames)
    return {"frame_mean": frames.mean(0).tolist(), "frame_std": (frames.std(0) + 1e-3).tolist(),
            "step_mean": steps.mean(0).tolist(), "step_std": (steps.std(0) + 1e-3).tolist()}
