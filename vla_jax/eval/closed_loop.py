"""Closed-loop evaluation as experiments call it: a trained policy over tasks and collaborators,
returned as flat metrics in the column schema of ``vla_jax.eval.results``, plus the ceiling and
floor policies scored on the very same episodes.

After training, ``vla_jax.train.vla_task`` serves the run's params as a ``CheckpointPolicy`` (the
model host's path: the loader's transform, the model, the run's codec) and writes
``evaluate_policy``'s dict as ``<run>/evaluation/closed_loop.json`` (every file there becomes
columns of results.md), and ``baseline_metrics`` into the experiment's baselines, so each table
shows where an arm sits between the scripted teleoperator and doing nothing. Tasks with two prompts (``pick_then_pass``, the long-horizon task) are driven by the
rule-based planner inside ``evaluate``.
"""

from __future__ import annotations

from vla_jax.eval.config import ClosedLoopConfig
from vla_jax.eval.policies import HoldStillPolicy, MeanActionPolicy, Policy, ScriptedPolicy
from vla_jax.eval.rollout import evaluate

CLOSED_LOOP_FILE = "closed_loop"  # <run>/evaluation/closed_loop.json


def evaluate_policy(policy: Policy, config: ClosedLoopConfig, prefix: str = "", progress: bool = False) -> dict[str, float]:
    """Flat metrics of one policy over every task of the config."""
    if not config.tasks or not config.collaborators:
        raise ValueError(f"ClosedLoopConfig: tasks and collaborators must be named (or resolved from the run), got {config.tasks}, {config.collaborators}")
    metrics: dict[str, float] = {}
    for task in config.tasks:
        result = evaluate(policy, task, config.n_worlds, config.collaborators, config.seed, config.rollout, progress)
        metrics.update(result.metrics(prefix))
    return metrics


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
