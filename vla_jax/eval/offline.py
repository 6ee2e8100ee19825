"""Offline evaluation on validation frames: action errors, aux loss, and the trivial baselines.

Every arm is scored in the same spaces whatever it was trained in: its normalised prediction is
decoded by its own codec to raw actions `[B, K, 23]`, and the raw prediction is then measured
(`vla_jax.eval.metrics`) in the raw space (`position_m`, `rotation_rad`, `joints_rad`) and,
re-encoded by the dataset's compact codec, in one compact space for every arm (`compact_l1`,
`compact_l2`, `compact_pca_l1`; for the compact arms this is exactly the space they train in).
Chunk steps past an episode's end are masked out. The baselines go through the very same
measurement: "zero delta" predicts the current state for the whole chunk, "mean action" the
training set's mean compact action applied to the current state.

The hand head is scored on its two parts apart: the aux loss and its two terms (`aux_keypoints`,
the keypoint MSE in normalised coordinates; `aux_target`, the target-cube term), the keypoint
error in pixels of the recorded images per camera and pooled, and the target accuracy
(`vla_jax.eval.metrics.hand_head_sums`).

The evaluation frames are a fixed random sample (seed 0) of each split, read once and kept.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.codec import ActionCodec, ActionSpaceConfig
from vla_jax.actions.normalize import normalize
from vla_jax.data.loader import Loader
from vla_jax.eval.config import EvalConfig
from vla_jax.eval.metrics import compact_errors, hand_head_sums, raw_action_errors
from vla_jax.models import vla
from vla_jax.train.objective import LossConfig, composite_loss
from vla_jax.train.step import DataParallel, make_predict_step

AUX_TERMS = ("aux_loss", "aux_keypoints", "aux_target")  # composite_loss's terms, scored offline


def fixed_frames(loader: Loader, max_frames: int, batch_size: int) -> list[dict[str, np.ndarray]]:
    """The first min(max_frames, frames) of the loader's seeded stream, in batches of batch_size.

    The last batch is filled up by wrapping around and carries `weight` 0 on the filler rows.
    """
    n = min(max_frames, loader.num_frames)
    if loader.config.batch_size != batch_size:
        raise ValueError("fixed_frames: the loader's batch size must equal the evaluation batch size")
    batches = []
    for start in range(0, n, batch_size):
        batch = loader.batch_at(start)
        batch["weight"] = (np.arange(start, start + batch_size) < n).astype(np.float32)
        batches.append(batch)
    return batches


class OfflineEvaluator:
    """evaluate(params, step) -> {split: {metric: value}}: the trainer's evaluation callback."""

    def __init__(self, actions: ActionSpaceConfig, codec: ActionCodec, loss_config: LossConfig, evaluation: EvalConfig,
                 model: vla.VLAConfig, stats: dict, splits: Mapping[str, Loader], parallel: DataParallel,
                 image_size: int):
        self.codec = codec  # the arm's own (`actions`), which its model predicts in
        # The common measuring space of every arm: the dataset's compact codec.
        self.reference = ActionCodec.from_stats(stats, "compact", actions.n_components, actions.normalization)
        self.parallel = parallel
        self.hand_head = loss_config.aux_weight > 0
        # Keypoint errors in pixels of the recorded images, per camera the loaders read.
        self.cameras, self.image_size = next(iter(splits.values())).config.cameras, image_size
        self.frames = {name: fixed_frames(loader, evaluation.max_frames, evaluation.batch_size)
                       for name, loader in splits.items()}

        def scored(params, batch):
            """Per-device sums: {metric: [1]} plus the weights they are divided by."""
            outputs, _ = vla.apply(params, batch, model, train=False, hand_head=self.hand_head)
            pred_raw = self.codec.decode(outputs["actions"].astype(jnp.float32), batch["state"])
            sums = self._action_sums(pred_raw, batch)
            if self.hand_head:
                target = self.codec.encode(batch["raw_actions"], batch["state"])
                _, terms = composite_loss(outputs, target, _drop_padding(batch), loss_config, self.codec)
                n = jnp.sum(batch["weight"])
                sums |= {name: (terms[name] * n, n) for name in AUX_TERMS} | self._hand_sums(outputs, batch)
            return jax.tree.map(lambda x: jnp.reshape(x, (1,)), sums)

        self._scored = make_predict_step(scored, parallel)

    def _action_sums(self, pred_raw, batch):
        """Raw-space errors, and compact-space errors in the reference codec's space, as sums."""
        mask = batch["action_mask"] & (batch["weight"][:, None] > 0)
        count = jnp.sum(mask.astype(jnp.float32))
        reference_pred = self.reference.encode(pred_raw, batch["state"])
        reference_true = self.reference.encode(batch["raw_actions"], batch["state"])
        errors = {
            **raw_action_errors(pred_raw, batch["raw_actions"], mask),
            **{f"compact_{k}": v for k, v in compact_errors(
                reference_pred, reference_true, mask, self.reference.n_pca).items()},
        }
        # Masked means times their weight: sums over batches then divide exactly.
        return {name: (value * count, count) for name, value in errors.items()}

    def _hand_sums(self, outputs, batch):
        return hand_head_sums(outputs["hand_keypoints"].astype(jnp.float32), batch["keypoints"],
                              batch["keypoints_visible"], outputs["target_logits"], batch["target_cube"],
                              self.cameras, self.image_size, batch["weight"])

    def __call__(self, params, step: int) -> dict[str, dict[str, float]]:
        results = {}
        for split, batches in self.frames.items():
            totals: dict[str, list[float]] = {}
            for batch in batches:
                sums = self.parallel.fetch(self._scored(params, self.parallel.shard_batch(batch)))
                for name, (value, weight) in sums.items():
                    total = totals.setdefault(name, [0.0, 0.0])
                    total[0] += float(np.sum(value))
                    total[1] += float(np.sum(weight))
            results[split] = {name: v / w for name, (v, w) in totals.items() if w > 0}
        return results

    def baselines(self) -> dict[str, dict[str, float]]:
        """The trivial predictors on the "val" frames, measured exactly like the model."""
        mean_compact = normalize(jnp.asarray(self.reference.stats.mean), self.reference.stats,
                                 self.reference.normalization)

        def predictors(batch):
            k = batch["raw_actions"].shape[1]
            state = batch["state"]
            zero_delta = jnp.broadcast_to(state[:, None, :], batch["raw_actions"].shape)
            mean = jnp.broadcast_to(mean_compact, (state.shape[0], k, mean_compact.shape[-1]))
            return {"zero delta": zero_delta, "mean action": self.reference.decode(mean, state)}

        @jax.jit
        def scored(batch):
            return {name: self._action_sums(pred, batch) for name, pred in predictors(batch).items()}

        totals: dict[str, dict[str, list[float]]] = {}
        for batch in self.frames["val"]:
            for baseline, sums in scored(batch).items():
                for name, (value, weight) in sums.items():
                    total = totals.setdefault(baseline, {}).setdefault(name, [0.0, 0.0])
                    total[0] += float(value)
                    total[1] += float(weight)
        return {b: {n: v / w for n, (v, w) in m.items() if w > 0} for b, m in totals.items()}


def _drop_padding(batch):
    """Filler rows of the last evaluation batch contribute nothing to the aux loss."""
    keep = batch["weight"] > 0
    return {**batch, "keypoints_visible": batch["keypoints_visible"] & keep[:, None],
            "target_cube": jnp.where(keep, batch["target_cube"], -1)}
