"""The paper's ablation arms, each an override dict on top of the run config defaults.

The paper's "Full Model" has action post-processing and the hand-pose auxiliary loss, and no
directional loss and no FiLM; each ablation arm changes one of those four choices. The prompt
arms change the prompt's wording (and FiLM with it); the collaborator arms change which
collaborators are trained on and which are held out. Each arm differs from `full` in what its
name says and nothing else (tests/test_experiments.py, one test per arm).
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
    Arm("+directional", "full + loss.directional_weight x the corrected directional loss on the physical delta "
        "pos and rotvec (the L1 kept; minimised where the L1 is)", {**FULL, "loss.action": "l1+directional"}),
    Arm("+directional_literal", "full + the same term in the paper's printed form (on the prediction itself, "
        "minimised by zero motion)", {**FULL, "loss.action": "l1+directional_literal"}),
    Arm("+explicit_prompt", "full with prompts that name the target cube (\"pick up the red cube\") instead of "
        "the tacit ones", {**FULL, "data.prompt": "explicit"}),
    Arm("+explicit_prompt+film", "+explicit_prompt + FiLM in every ViT block",
        {**FULL, "data.prompt": "explicit", "model.film": True}),
    Arm("train_A", "full trained on collaborator A; B and C held out", {**FULL, "data.heldout_collaborators": ("B", "C")}),
    Arm("train_AB", "full trained on collaborators A and B; C held out",
        {**FULL, "data.collaborators": ("A", "B"), "data.heldout_collaborators": ("C",)}),
):
    ARMS.register(arm.name, arm)
