"""The paper's ablation arms, each an override dict on top of the run config defaults.

The paper's "Full Model" has action post-processing and the hand-pose auxiliary loss, and no
directional loss and no FiLM; every other arm changes one of those four choices.
"""

from vla_jax.config.registry import Registry
from vla_jax.experiment.spec import Arm

FULL = {
    "actions.kind": "compact",
    "loss.action": "l1",
    "loss.aux_weight": 1.0,
    "model.film": False,
}

ARMS: Registry[Arm] = Registry("arm")
for arm in (
    Arm("full", "post-processed actions + hand-pose aux loss; no FiLM, no directional loss", FULL),
    Arm("+film", "full + FiLM in every ViT block", {**FULL, "model.film": True}),
    Arm("-aux", "full without the hand-pose auxiliary loss (hand head off)", {**FULL, "loss.aux_weight": 0.0}),
    Arm("-postproc", "full on raw 23-D actions (normalised), no delta/rotvec/PCA", {**FULL, "actions.kind": "identity"}),
    Arm("+directional", "full + the directional loss (corrected form) on delta pos and rotvec",
        {**FULL, "loss.action": "directional"}),
    Arm("+directional_literal", "full + the directional loss as printed in the paper",
        {**FULL, "loss.action": "directional_literal"}),
):
    ARMS.register(arm.name, arm)
