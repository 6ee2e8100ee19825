"""The paper's "action post-processing": raw 23-D actions <-> the compact space the model predicts.

Raw action and state layout: `[pos(3), quat(4) (w, x, y, z), hand_joints(16)]` (metres, radians).
Compact action: `[delta_pos(3), rotvec(3), pca(k)]` with, relative to the current state
`(p, q, j)`:

- position: `a_p = p + a_p'` (the model predicts the delta `a_p'`);
- rotation: `a_r = q * d` (Hamilton product, delta `d` on the right, as in the paper) and the model
  predicts `log(d)`, the **rotation vector** `axis * angle`. *Departure from the paper*: it prints
  the predicted rotation as `(x, y, z) / sqrt(1 - w^2)` for `d = (w, x, y, z)`. That is the unit
  rotation axis; it drops the angle, so `d` cannot be recovered from it. We use the log map
  `2 * atan2(|v|, w) * v / |v|`, which is invertible (see `rotation.quat_to_rotvec`);
- hand joints: the top `k` principal components of the training data's 16 joint positions.

Letters: K action chunk, A action dim, J hand joints. Everything is pure JAX and works on any
leading batch dimensions. `ActionCodec` adds the normaliser and is what the train step, the
evaluation and the server call.
"""

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions import normalize as norm
from vla_jax.actions.rotation import (
    quat_conjugate,
    quat_mul,
    quat_normalize,
    quat_to_rotvec,
    rotvec_to_quat,
)
from vla_jax.config.overrides import require
from vla_jax.rig import JOINTS, NUM_HAND_JOINTS, POSITION, QUATERNION, RAW_DIM

COMPACT_POSE_DIM = 6  # delta_pos(3) + rotvec(3)
# The compact action's parts: [delta_pos(3), rotvec(3), pca(k)].
DELTA_POSITION, ROTATION_VECTOR, HAND_PCA = slice(0, 3), slice(3, COMPACT_POSE_DIM), slice(COMPACT_POSE_DIM, None)
CODEC_KINDS = ("compact", "identity")


@dataclasses.dataclass(frozen=True)
class ActionSpaceConfig:
    """The paper's action post-processing: "compact" (delta pos, rotvec, PCA) or "identity" (raw 23-D)."""

    kind: Literal["compact", "identity"] = "compact"
    n_components: int = 4
    normalization: Literal["bounds", "gaussian"] = "bounds"

    def __post_init__(self):
        require(self, "n_components", 1 <= self.n_components <= NUM_HAND_JOINTS,
                f"an integer in [1, {NUM_HAND_JOINTS}] (principal components of the {NUM_HAND_JOINTS} hand joints)")


def encode_position(target_pos, current_pos):
    """`a_p' = a_p - p`: the delta `[..., 3]` from the current to the target position."""
    return target_pos - current_pos


def decode_position(delta, current_pos):
    """`a_p = p + a_p'` (paper, "Action Post-processing")."""
    return current_pos + delta


def encode_rotation(target_quat, current_quat):
    """Rotation vector `[..., 3]` of the delta `d = conj(q) * a_r`, so that `a_r = q * d`.

    The paper's printed form `(x, y, z) / sqrt(1 - w^2)` is only the axis of `d`; we return
    `axis * angle` (angle in `[0, pi]`), which `decode_rotation` inverts.
    """
    delta = quat_mul(quat_conjugate(quat_normalize(current_quat)), quat_normalize(target_quat))
    return quat_to_rotvec(delta)


def decode_rotation(rotvec, current_quat):
    """`a_r = q * exp(rotvec)`, a unit quaternion `[..., 4]`.

    Equal to the encoded target up to sign; with `|rotvec| <= pi` it lies in the hemisphere of `q`
    (`dot(q, a_r) >= 0`), so decoded chunks do not flip sign from step to step.
    """
    return quat_mul(quat_normalize(current_quat), rotvec_to_quat(rotvec))


@dataclasses.dataclass(frozen=True)
class PCA:
    """Principal components of hand-joint positions (a registered pytree).

    mean `[J]`; components `[k, J]`, orthonormal rows in descending variance (sign fixed so each
    row's largest-magnitude entry is positive); explained_variance_ratio `[J]`: the ratio of
    **every** component (the full curve, summing to 1), whatever `k` is kept.
    JSON form: `{"mean": [J], "components": [k][J], "explained_variance_ratio": [J]}`.
    """

    mean: jax.Array
    components: jax.Array
    explained_variance_ratio: jax.Array

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    def top(self, k: int) -> "PCA":
        """The same PCA keeping only the `k` leading components."""
        if not 1 <= k <= self.n_components:
            raise ValueError(f"PCA.top: k must be in 1..{self.n_components}, got {k}")
        return dataclasses.replace(self, components=self.components[:k])

    def to_json(self) -> dict:
        return {
            "mean": np.asarray(self.mean, np.float64).tolist(),
            "components": np.asarray(self.components, np.float64).tolist(),
            "explained_variance_ratio": np.asarray(self.explained_variance_ratio, np.float64).tolist(),
        }

    @classmethod
    def from_json(cls, data: dict, source: str = "hand PCA") -> "PCA":
        """Inverse of `to_json`; `source` names the place in error messages (e.g. "stats.json['hand_pca']")."""
        expected = "{'mean': [J], 'components': [k][J], 'explained_variance_ratio': [J]}"
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a dict {expected}, got {type(data).__name__}")
        missing = [f for f in ("mean", "components", "explained_variance_ratio") if f not in data]
        if missing:
            raise ValueError(f"{source}: missing fields {missing}; expected {expected}")
        try:
            mean = np.asarray(data["mean"], np.float64)
            components = np.asarray(data["components"], np.float64)
            ratio = np.asarray(data["explained_variance_ratio"], np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{source}: fields must be numeric lists shaped {expected} ({error})") from None
        n_joints = mean.shape[0] if mean.ndim == 1 else -1
        if (
            mean.ndim != 1
            or components.ndim != 2
            or components.shape[1] != n_joints
            or not 1 <= components.shape[0] <= n_joints
            or ratio.shape != (n_joints,)
        ):
            raise ValueError(
                f"{source}: expected {expected}, got mean {mean.shape}, components {components.shape}, "
                f"explained_variance_ratio {ratio.shape}"
            )
        return cls(*(jnp.asarray(a, jnp.float32) for a in (mean, components, ratio)))


jax.tree_util.register_dataclass(
    PCA, data_fields=["mean", "components", "explained_variance_ratio"], meta_fields=[]
)


def fit_pca(joints, n_components: int | None = None) -> PCA:
    """PCA of `joints [N, J]` (numpy, float64 eigendecomposition of the covariance).

    Keeps `n_components` components (all `J` if None); `explained_variance_ratio` always covers
    all `J`, which is the curve the paper's "4 components explain 96 %" analysis reads.
    """
    x = np.asarray(joints, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"fit_pca: expected joints shaped [N >= 2, J], got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("fit_pca: joints contain non-finite values")
    n_joints = x.shape[1]
    k = n_joints if n_components is None else n_components
    if not 1 <= k <= n_joints:
        raise ValueError(f"fit_pca: n_components must be in 1..{n_joints}, got {n_components}")
    mean = x.mean(axis=0)
    covariance = np.cov(x - mean, rowvar=False, bias=True).reshape(n_joints, n_joints)
    variances, vectors = np.linalg.eigh(covariance)  # ascending
    order = np.argsort(variances)[::-1]
    variances = np.clip(variances[order], 0.0, None)
    components = vectors[:, order].T
    if variances.sum() <= 0:
        raise ValueError("fit_pca: the joints have zero variance; PCA is undefined")
    # Eigenvectors have arbitrary sign; fix it so refits on the same data agree.
    largest = np.argmax(np.abs(components), axis=1)
    components *= np.sign(components[np.arange(n_joints), largest])[:, None]
    ratio = variances / variances.sum()
    return PCA(*(jnp.asarray(a, jnp.float32) for a in (mean, components[:k], ratio)))


# GPUs run float32 matmuls in TF32 by default (~1e-3 relative error), which would make the codec's
# round trip lossy; these products are tiny ([..., 16] x [16, k]), so full precision costs nothing.
_FULL_PRECISION = jax.lax.Precision.HIGHEST


def pca_encode(pca: PCA, joints):
    """Joint positions `[..., J]` -> PCA coordinates `[..., k]` (k = `pca.n_components`)."""
    return jnp.matmul(joints - pca.mean, pca.components.T, precision=_FULL_PRECISION)


def pca_decode(pca: PCA, z):
    """PCA coordinates `[..., k]` -> joint positions `[..., J]` (inverse PCA)."""
    return pca.mean + jnp.matmul(z, pca.components, precision=_FULL_PRECISION)


def compact_actions(raw, state, pca: PCA):
    """Un-normalised compact actions `[..., 6 + k]` from raw actions `[..., 23]` and states `[..., 23]`.

    `raw` and `state` broadcast against each other: for a chunk `[..., K, 23]` relative to one
    current state, pass `state[..., None, :]`. The data pipeline computes the "compact_action"
    statistics with this function, so they match what `ActionCodec.encode` produces.
    """
    return jnp.concatenate(
        [
            encode_position(raw[..., POSITION], state[..., POSITION]),
            encode_rotation(raw[..., QUATERNION], state[..., QUATERNION]),
            pca_encode(pca, raw[..., JOINTS]),
        ],
        axis=-1,
    )


def raw_from_compact(compact, state, pca: PCA):
    """Inverse of `compact_actions`: `[..., 6 + k]` -> raw `[..., 23]` (unit quaternions)."""
    return jnp.concatenate(
        [
            decode_position(compact[..., DELTA_POSITION], state[..., POSITION]),
            decode_rotation(compact[..., ROTATION_VECTOR], state[..., QUATERNION]),
            pca_decode(pca, compact[..., HAND_PCA]),
        ],
        axis=-1,
    )


@dataclasses.dataclass(frozen=True)
class ActionCodec:
    """Normalised model-space actions <-> raw actions, for whole chunks `[..., K, A]`.

    kind "compact": `A = 6 + k`, `[delta_pos, rotvec, pca(k)]` normalised with the dataset's
    "compact_action" statistics (first `6 + k` dims). kind "identity" (the "no post-processing"
    ablation arm): `A = 23`, raw actions normalised with the "raw_action" statistics; the
    quaternion is renormalised on decode. A registered pytree (arrays are leaves, `kind`,
    `normalization` and `clip` are static), so it can be closed over or passed into `jit`.
    """

    kind: str
    normalization: str
    clip: bool
    stats: norm.NormStats
    pca: PCA | None

    @classmethod
    def from_stats(
        cls,
        stats: dict,
        kind: str = "compact",
        n_components: int = 4,
        normalization: str = "bounds",
        clip: bool = False,
    ) -> "ActionCodec":
        """Build from a stats.json dict (docs/ARCHITECTURE.md): keys "raw_action", "compact_action", "hand_pca"."""
        if kind not in CODEC_KINDS:
            raise ValueError(f"ActionCodec: kind must be one of {CODEC_KINDS}, got {kind!r}")
        if normalization not in norm.KINDS:
            raise ValueError(f"ActionCodec: normalization must be one of {norm.KINDS}, got {normalization!r}")
        needed = ("raw_action",) if kind == "identity" else ("compact_action", "hand_pca")
        missing = [key for key in needed if key not in stats]
        if missing:
            raise ValueError(f"stats.json: missing {missing}, needed by the {kind!r} action codec")
        if kind == "identity":
            raw_stats = norm.NormStats.from_json(stats["raw_action"], "stats.json['raw_action']")
            if raw_stats.dim != RAW_DIM:
                raise ValueError(f"stats.json['raw_action']: expected {RAW_DIM} dims, got {raw_stats.dim}")
            return cls(kind, normalization, clip, raw_stats, None)
        pca = PCA.from_json(stats["hand_pca"], "stats.json['hand_pca']")
        if pca.mean.shape[0] != NUM_HAND_JOINTS:
            raise ValueError(f"stats.json['hand_pca']: expected {NUM_HAND_JOINTS} joints, got {pca.mean.shape[0]}")
        if not 1 <= n_components <= pca.n_components:
            raise ValueError(f"ActionCodec: n_components must be in 1..{pca.n_components}, got {n_components}")
        compact_stats = norm.NormStats.from_json(stats["compact_action"], "stats.json['compact_action']")
        if compact_stats.dim < COMPACT_POSE_DIM + n_components:
            raise ValueError(
                f"stats.json['compact_action']: has {compact_stats.dim} dims, "
                f"need at least {COMPACT_POSE_DIM + n_components} for {n_components} PCA components"
            )
        dim = COMPACT_POSE_DIM + n_components
        return cls(kind, normalization, clip, compact_stats.slice(0, dim), pca.top(n_components))

    @property
    def dim(self) -> int:
        """A: the model's action dimension (6 + k for "compact", 23 for "identity")."""
        return self.stats.dim

    @property
    def n_pca(self) -> int:
        """Number of PCA dimensions at the end of the action vector (0 for "identity")."""
        return 0 if self.pca is None else self.pca.n_components

    def encode(self, raw_actions, state):
        """Raw actions `[..., K, 23]`, current state `[..., 23]` -> normalised actions `[..., K, A]`."""
        _check_last_dim("ActionCodec.encode: raw actions", raw_actions, RAW_DIM)
        _check_last_dim("ActionCodec.encode: state", state, RAW_DIM)
        if self.kind == "identity":
            unnormalised = raw_actions
        else:
            unnormalised = compact_actions(raw_actions, state[..., None, :], self.pca)
        return norm.normalize(unnormalised, self.stats, self.normalization, self.clip)

    def decode(self, actions, state):
        """Normalised actions `[..., K, A]`, current state `[..., 23]` -> raw actions `[..., K, 23]`."""
        _check_last_dim("ActionCodec.decode: actions", actions, self.dim)
        _check_last_dim("ActionCodec.decode: state", state, RAW_DIM)
        unnormalised = norm.unnormalize(actions, self.stats, self.normalization)
        if self.kind == "identity":
            return unnormalised.at[..., QUATERNION].set(quat_normalize(unnormalised[..., QUATERNION]))
        return raw_from_compact(unnormalised, state[..., None, :], self.pca)


jax.tree_util.register_dataclass(
    ActionCodec, data_fields=["stats", "pca"], meta_fields=["kind", "normalization", "clip"]
)


def _check_last_dim(what: str, x, expected: int):
    if x.ndim == 0 or x.shape[-1] != expected:
        raise ValueError(f"{what}: expected last dimension {expected}, got shape {x.shape}")
