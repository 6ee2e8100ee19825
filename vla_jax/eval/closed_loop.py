"""Closed-loop evaluation as experiments call it: a trained policy over tasks and collaborators,
returned as flat metrics in the column schema of ``vla_jax.eval.results``, plus the ceiling and
floor policies scored on the very same episodes.

After training, ``vla_jax.experiment.task`` writes the flat metrics of ``evaluate_checkpoint``'s
outcomes as ``<run>/evaluation/closed_loop.json`` (every file there becomes columns of
results.md) and the outcomes themselves beside it (``results.OUTCOMES_FILE``), and
``baseline_metrics`` into the experiment's baselines, so each table shows where an arm sits
between the scripted teleoperator and doing nothing. Tasks with two prompts (``pick_then_pass``, the long-horizon task) are driven by the
rule-based planner inside ``evaluate``.
"""

from __future__ import annotations

import os

from vla_jax.atomic import write_json
from vla_jax.eval.config import CLOSED_LOOP_FILE, ClosedLoopConfig
from vla_jax.eval.policies import HoldStillPolicy, MeanActionPolicy, Policy, ScriptedPolicy, TrainedPolicy
from vla_jax.eval.results import OUTCOMES_FILE, write_outcomes
from vla_jax.eval.rollout import EvalResult, evaluate

def evaluate_tasks(policy: Policy, config: ClosedLoopConfig, progress: bool = False) -> list[EvalResult]:
    """One ``EvalResult`` per task of the config: every collaborator's ``n_worlds`` episodes."""
    if not config.tasks or not config.collaborators:
        raise ValueError(f"ClosedLoopConfig: tasks and collaborators must be named (or resolved from the run), got {config.tasks}, {config.collaborators}")
    return [evaluate(policy, task, config.n_worlds, config.collaborators, config.seed, config.rollout, progress)
            for task in config.tasks]


def evaluate_policy(policy: Policy, config: ClosedLoopConfig, prefix: str = "", progress: bool = False) -> dict[str, float]:
    """Flat metrics of one policy over every task of the config."""
    metrics: dict[str, float] = {}
    for result in evaluate_tasks(policy, config, progress):
        metrics.update(result.metrics(prefix))
    return metrics


def write_closed_loop(directory: str | os.PathLike, results: list[EvalResult]) -> dict[str, float]:
    """Writes ``closed_loop.json`` (the flat metrics) and ``results.OUTCOMES_FILE`` (every
    episode's outcome) into ``directory``; returns the metrics. The experiments and
    ``python -m vla_jax.eval`` both write through here, so their files compare byte for byte."""
    os.makedirs(directory, exist_ok=True)
    metrics = {k: float(v) for result in results for k, v in result.metrics().items()}
    outcomes = os.path.join(directory, OUTCOMES_FILE)
    write_outcomes(f"{outcomes}.tmp-{os.getpid()}", {result.task: result.outcomes for result in results})
    os.replace(f"{outcomes}.tmp-{os.getpid()}", outcomes)
    # Last and whole (a temporary file and one rename): a resumed run that finds it rolls out nothing.
    write_json(os.path.join(directory, f"{CLOSED_LOOP_FILE}.json"), metrics, indent=1, sort_keys=True)
    return metrics


def evaluate_checkpoint(checkpoint_dir: str | os.PathLike, config: ClosedLoopConfig, step: int | None = None,
                        progress: bool = False) -> list[EvalResult]:
    """Closed-loop results, one per task, of a training run's checkpoint (the run directory or its checkpoints/;
    the latest step unless ``step``), served exactly as the model host serves it
    (``CheckpointPolicy.load``: the run's transforms, the model, its codec and dataset statistics).
    Render at the run's recording size (``config.rollout.render_size`` = its data.sim_image_size).
    """
    # Imported here: loading pulls in the model and orbax, which the baselines do not need.
    from vla_jax.inference.checkpoint_policy import CheckpointPolicy

    staged = CheckpointPolicy.load(checkpoint_dir, step=step)
    return evaluate_tasks(TrainedPolicy(staged), config, progress=progress)


def baseline_policies(stats: dict, chunk: int = 16, n_components: int = 4, normalization: str = "bounds") -> dict[str, Policy]:
    """The ceiling and the floors every table shows: {"scripted", "hold still", "mean action"}."""
    return {
        "scripted": ScriptedPolicy(),
        "hold still": HoldStillPolicy(chunk),
        "mean action": MeanActionPolicy(stats, chunk, n_components, normalization),
    }


def baseline_metrics(stats: dict, config: ClosedLoopConfig, chunk: int = 16, n_components: int = 4,
                     normalization: str = "bounds", progress: bool = False) -> dict[str, dict[str, float]]:
    """{baseline name: flat metrics} on the same episodes as the arms (same seed, worlds, tasks)."""
    policies = baseline_policies(stats, chunk, n_components, normalization)
    return {name: evaluate_policy(policy, config, progress=progress) for name, policy in policies.items()}
