"""The one registry of named experiments: `python experiments/run.py --exp NAME`."""

from configs.arms import ARMS
from configs.sizes import SIZES
from vla_jax.config.registry import Registry
from vla_jax.experiment.spec import Experiment, check_registries

EXPERIMENTS: Registry[Experiment] = Registry("experiment")


def _register(experiment: Experiment) -> None:
    EXPERIMENTS.register(experiment.name, experiment)


_register(Experiment(
    "ablation_film", "Does FiLM conditioning of both ViTs on the prompt help? (paper: ablation figure)",
    "ablation", arms=("full", "+film"),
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
    "long_horizon",
    "Train on pick and pass episodes; roll out pick-then-pass with the rule-based planner switching "
    "prompts (paper: 1 success in 10 real trials)",
    "ablation", arms=("full",),
    overrides={"data.task": "pick+pass", "eval.closed_loop.tasks": ("pick_then_pass", "pick", "pass")},
))
_register(Experiment(
    "action_space",
    "Hand-joint PCA explained variance (components for 96 %) and raw vs delta position distributions",
    "action_space", arms=(),
))
_register(Experiment(
    "paper", "The paper's hyperparameters at the 7B size (batch 6 per device x 4, 20 epochs; for a GPU)",
    "ablation", arms=("full",), size="paper",
))

check_registries(EXPERIMENTS, ARMS, SIZES)
