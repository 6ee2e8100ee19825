"""The composite training loss: action loss + aux_weight * hand-pose auxiliary loss.

Action loss on the normalised action chunk `[B, K, A]`, masked to the chunk steps inside the
episode (`action_mask [B, K]`):
- "l1": L1 on every dimension (OFT's L1 regression).
- "directional" / "directional_literal": the directional loss (`vla_jax.losses`, corrected form
  or the paper's printed form) on the delta-position triple `[0:3]` and on the rotation-vector
  triple `[3:6]`, plus L1 on the PCA hand dimensions `[6:]`, so the hand is trained as in "l1".
  The triples are the model's normalised outputs; the directional loss then weighs direction
  in the space the model predicts in.
Aux loss (`vla_jax.losses.hand_aux_loss`): L2 on the collaborator's 2-D hand keypoints in every
camera where they are visible, plus the target-cube term. Every term is returned for logging.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp

from vla_jax import losses
from vla_jax.experiment.config import LossConfig

POSITION, ROTATION, HAND = slice(0, 3), slice(3, 6), slice(6, None)


def action_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, config: LossConfig):
    """(loss, terms) of the normalised chunk prediction `[B, K, A]` against the encoded target."""
    pred = pred.astype(jnp.float32)
    if config.action == "l1":
        loss = losses.l1_loss(pred, target, mask)
        return loss, {"action_l1": loss}
    variant = "corrected" if config.action == "directional" else "literal"
    position = losses.directional_loss(pred[..., POSITION], target[..., POSITION], config.directional_r, variant, mask)
    rotation = losses.directional_loss(pred[..., ROTATION], target[..., ROTATION], config.directional_r, variant, mask)
    hand = losses.l1_loss(pred[..., HAND], target[..., HAND], mask)
    return position + rotation + hand, {
        "action_directional_position": position, "action_directional_rotation": rotation, "action_l1_hand": hand,
    }


def composite_loss(
    outputs: Mapping[str, jax.Array], target: jax.Array, batch: Mapping[str, jax.Array], config: LossConfig
):
    """(total, terms): terms hold `action_loss`, `aux_loss` (unweighted) and each of their parts."""
    act, terms = action_loss(outputs["actions"], target, batch["action_mask"], config)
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
