"""The one registry of named experiments: `python experiments/run.py --exp NAME`."""

from configs.arms import ARMS
from configs.sizes import SIZES
from vla_jax.config.registry import Registry
from vla_jax.experiment.spec import Experiment, check_registries

EXPERIMENTS: Registry[Experiment] = Registry("experiment")


def _register(experiment: Experiment) -> None:
    EXPERIMENTS.register(experiment.name, experiment)


# FiLM conditions the ViTs on the prompt; within one task every episode has the same prompt,
# where FiLM is a constant learned affine. On the pick + pass mixture the prompt varies.
PROMPTS_VARY = {"data.task": "pick+pass"}

_register(Experiment(
    "ablation_film", "Does FiLM conditioning of both ViTs on the prompt help? (paper: ablation figure; the main "
    "job, on pick, where every prompt is the same: tacit_vs_explicit tests FiLM where prompts vary)",
    "ablation", arms=("full", "+film"),
))
_register(Experiment(
    "tacit_vs_explicit",
    "What language carries against what body language carries: prompts that leave the cube to the gesture "
    "(the paper's) or name it, with and without FiLM, on pick + pass",
    "ablation", arms=("full", "+film", "+explicit_prompt", "+explicit_prompt+film"), overrides=PROMPTS_VARY,
))
_register(Experiment(
    "ablation_aux", "Does the hand-pose auxiliary loss help? (paper: consistent modest gains)",
    "ablation", arms=("full", "-aux"),
))
_register(Experiment(
    "ablation_postproc", "Does action post-processing (delta pos, rotvec, PCA) help? (paper: the largest gain)",
    "ablation", arms=("full", "-postproc"),
))
_register(Experiment(
    "ablation_directional", "The directional loss, corrected and as printed (paper: it hurts)",
    "ablation", arms=("full", "+directional", "+directional_literal"),
))
_register(Experiment(
    "ablation_all", "Every arm of the paper's ablation figure",
    "ablation", arms=("full", "+film", "-aux", "-postproc", "+directional", "+directional_literal"),
))
_register(Experiment(
    "trainer_overfitting",
    "Train with collaborator A; aux loss on held-out A and on B during training (paper: two-curve figure)",
    "overfitting", arms=("full",),
    overrides={"data.collaborators": ("A",), "data.heldout_collaborators": ("B",), "train.eval_every": 50},
))
_register(Experiment(
    "collaborator_generalisation",
    "Train on A, test on B and C; train on A + B, test on C: aux loss on each collaborator during training, and "
    "closed loop per collaborator (the study the paper could not run)",
    "overfitting", arms=("train_A", "train_AB"), overrides={"train.eval_every": 50},
))
_register(Experiment(
    "long_horizon",
    "Train on pick and pass episodes; roll out pick-then-pass with the rule-based planner switching "
    "prompts (paper: 1 success in 10 real trials)",
    "ablation", arms=("full",),
    overrides={"data.task": "pick+pass", "eval.closed_loop.tasks": ("pick_then_pass", "pick", "pass")},
))
_register(Experiment(
    "recipe",
    "The full arm alone at the study preset, rolled out on 64 worlds of pick per collaborator (A, "
    "and the unseen B): measures the training recipe's levers closed loop (docs/EVALUATION.md)",
    "ablation", arms=("full",), size="study",
    overrides={"data.heldout_collaborators": ("B",)},
))
_register(Experiment(
    "action_space",
    "Hand-joint PCA explained variance (components for 96 %) and raw vs delta position distributions",
    "action_space", arms=("full",),  # the dataset its config names; nothing is trained
))
_register(Experiment(
    "paper", "The paper's hyperparameters at the 7B size (batch 6 per device x 4, 20 epochs; for a GPU)",
    "ablation", arms=("full",), size="paper",
))

check_registries(EXPERIMENTS, ARMS, SIZES)
