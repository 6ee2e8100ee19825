"""The composite training loss: action loss + aux_weight * hand-pose auxiliary loss.

Action loss on the normalised action chunk `[B, K, A]`, masked to the chunk steps inside the
episode (`action_mask [B, K]`). `loss.action` names what it minimises:

- "l1" (the paper's full model, OFT's L1 regression): `L1 = mean |pred - y|` over every
  normalised dimension. Minimised by `pred = y` (per dimension, by the conditional median).
- "l1+directional": `L1 + directional_weight * D`, the L1 kept whole and one term added.
  `D` is the mean over the two pose triples (delta position, rotation vector) of the corrected
  directional loss `r |e_par| / (|y| + r) + |e_perp|` (`vla_jax.losses.directional_loss`,
  `e = pred - y`), taken on the *physical* deltas: the normalised outputs decoded by the codec's
  normaliser, so zero motion is the zero vector and direction is direction in the robot's frame.
  `D` is zero exactly at `pred = y`; it adds cost for error across the true motion in full and
  for error along it only by `r / (|y| + r)`, so its minimiser is the L1's and it changes which
  errors the optimiser removes first (direction before magnitude).
- "l1+directional_literal": the same with the paper's printed form on the prediction itself,
  `r |x_par| / (|y| + r) + |x_perp|` with `x = pred`. That term is minimised by `x = 0` (zero
  motion), not by `x = y`, so the sum pulls the prediction from the L1's `y` towards rest; kept
  as its own arm because it is what the paper wrote.

Each triple is divided by one number, the mean of its three normaliser scales (one normalised
unit in metres or radians), before `D` is taken. A scalar keeps direction and the zero vector;
it puts `D` on the L1's scale, where `directional_r` (0.1 normalised units) is stated. With
errors Gaussian and equally large in every dimension, `E|e| = 2 E|e_i|` for a 3-vector, so
`directional_weight = 0.5` makes the added term at most the size of the L1.

Aux loss (`vla_jax.losses.hand_aux_loss`): L2 on the collaborator's 2-D hand keypoints in every
camera where they are visible, plus the target-cube term. Every term is returned for logging.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, Mapping

import jax
import jax.numpy as jnp

from vla_jax import losses
from vla_jax.actions.codec import DELTA_POSITION, ROTATION_VECTOR, ActionCodec
from vla_jax.actions.normalize import scale, unnormalize
from vla_jax.config.overrides import require

DIRECTIONAL_VARIANT = {"l1+directional": "corrected", "l1+directional_literal": "literal"}


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Composite loss = action loss + aux_weight * hand-pose auxiliary loss."""

    # "l1": L1 on every action dim. "l1+directional" / "l1+directional_literal": the same L1 plus
    # directional_weight x the directional loss (corrected form / the paper's printed form) on
    # the physical delta-position and rotation-vector triples (the module docstring).
    action: Literal["l1", "l1+directional", "l1+directional_literal"] = "l1"
    directional_weight: float = 0.5
    directional_r: float = 0.1  # in normalised units of each triple's scale
    aux_weight: float = 1.0  # 0 disables the hand head (the "-aux" arm)
    target_loss: Literal["l2", "ce"] = "l2"  # the target-cube term: L2 on softmax (paper) or cross-entropy

    def __post_init__(self):
        require(self, "directional_r", math.isfinite(self.directional_r) and self.directional_r > 0,
                "a finite number > 0")
        require(self, "aux_weight", math.isfinite(self.aux_weight) and self.aux_weight >= 0,
                "a finite number >= 0 (0: no hand head)")
        require(self, "directional_weight", math.isfinite(self.directional_weight) and self.directional_weight >= 0,
                "a finite number >= 0")


def directional_terms(pred: jax.Array, target: jax.Array, mask: jax.Array, codec: ActionCodec,
                      config: LossConfig) -> dict[str, jax.Array]:
    """The directional loss of each pose triple on the physical deltas, in normalised-scale units."""
    variant = DIRECTIONAL_VARIANT[config.action]
    physical_pred = unnormalize(pred, codec.stats, codec.normalization)
    physical_true = unnormalize(target, codec.stats, codec.normalization)
    scales = scale(codec.stats, codec.normalization)
    terms = {}
    for name, part in (("position", DELTA_POSITION), ("rotation", ROTATION_VECTOR)):
        unit = jnp.mean(scales[part])
        terms[name] = losses.directional_loss(physical_pred[..., part] / unit, physical_true[..., part] / unit,
                                              config.directional_r, variant, mask)
    return terms


def action_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, config: LossConfig, codec: ActionCodec):
    """(loss, terms) of the normalised chunk prediction `[B, K, A]` against the encoded target."""
    pred = pred.astype(jnp.float32)
    l1 = losses.l1_loss(pred, target, mask)
    if config.action == "l1":
        return l1, {"action_l1": l1}
    parts = directional_terms(pred, target, mask, codec, config)
    directional = 0.5 * (parts["position"] + parts["rotation"])
    return l1 + config.directional_weight * directional, {
        "action_l1": l1, "action_directional": directional,
        "action_directional_position": parts["position"], "action_directional_rotation": parts["rotation"],
    }


def composite_loss(
    outputs: Mapping[str, jax.Array], target: jax.Array, batch: Mapping[str, jax.Array], config: LossConfig,
    codec: ActionCodec,
):
    """(total, terms): terms hold `action_loss`, `aux_loss` (unweighted) and each of their parts."""
    act, terms = action_loss(outputs["actions"], target, batch["action_mask"], config, codec)
    terms = {**terms, "action_loss": act}
    total = act
    if config.aux_weight > 0:
        aux_terms = losses.hand_aux_loss(
            outputs["hand_keypoints"].astype(jnp.float32), batch["keypoints"], batch["keypoints_visible"],
            outputs["target_logits"].astype(jnp.float32), batch["target_cube"], target_loss=config.target_loss,
        )
        aux = aux_terms["total"]
        terms |= {f"aux_{k}": v for k, v in aux_terms.items() if k != "total"}
        terms["aux_loss"] = aux
        total = total + config.aux_weight * aux
    return total, terms
