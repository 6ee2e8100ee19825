"""Runs a named experiment: every (sweep point, arm, seed), then its results table and figures.

Layout under the workdir:

    <workdir>/<experiment>/
        results.md, results.csv, baselines.json, figures/*.png
        <arm>[@<sweep point>]/seed_<k>/
            config.json, metrics.jsonl, tensorboard/, checkpoints/, evaluation/offline.json

A run whose `evaluation/offline.json` exists is complete and is not run again (so an
interrupted experiment re-launched with `--resume` only finishes what is missing; without
`--resume`, a run directory with checkpoints but no evaluation is an error, not overwritten).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Mapping, Sequence

from vla_jax.config.overrides import to_dict
from vla_jax.config.registry import Registry
from vla_jax.experiment import reports
from vla_jax.experiment.results import EVALUATION_DIR, run_dir
from vla_jax.experiment.spec import Arm, Experiment, Overrides, SizePreset, resolve_run_config


@dataclasses.dataclass(frozen=True)
class Launch:
    """What the command line asked for, beyond the experiment's own definition."""

    size: str | None = None  # None: the experiment's default size
    seeds: int | None = None  # None: the experiment's default number of seeds
    workdir: str = "runs"
    overrides: Overrides = dataclasses.field(default_factory=dict)  # --set
    sweep: Sequence[Overrides] = ()  # --sweep points (cartesian product already expanded)
    resume: bool = False


def sweep_label(point: Mapping[str, Any]) -> str:
    """A directory-safe label of a sweep point: `train.lr=1e-4,model.film=true`."""
    return ",".join(f"{k}={v}" for k, v in point.items()).replace("/", "_").replace(" ", "")


def plan(experiment: Experiment, arms: Registry[Arm], sizes: Registry[SizePreset], launch: Launch):
    """Every run of the experiment as (label, RunConfig) in execution order; configs fully resolved."""
    size = sizes.get(launch.size or experiment.size)
    points = list(launch.sweep) or list(experiment.sweep() if experiment.sweep else []) or [{}]
    seeds = launch.seeds if launch.seeds is not None else experiment.seeds
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    runs = []
    for point in points:
        for arm_name in experiment.arms:
            label = arm_name + (f"@{sweep_label(point)}" if point else "")
            for seed in range(seeds):
                config = resolve_run_config(experiment, arms.get(arm_name), size, seed, point, launch.overrides)
                runs.append((label, config))
    return runs


def run_experiment(
    experiment: Experiment, arms: Registry[Arm], sizes: Registry[SizePreset], launch: Launch
) -> str:
    """Runs what is missing of the experiment and writes its report; returns the results.md path."""
    # Imported here: the training stack (JAX, the model, the data) is only needed to run.
    import jax

    from vla_jax.train.vla_task import train_and_evaluate

    exp_dir = os.path.abspath(os.path.join(launch.workdir, experiment.name))
    if experiment.kind == "action_space":
        config = resolve_run_config(experiment, arms.get("full"), sizes.get(launch.size or experiment.size), 0,
                                    {}, launch.overrides)
        return reports.action_space_report(experiment, config, exp_dir)
    runs = plan(experiment, arms, sizes, launch)
    labels = list(dict.fromkeys(label for label, _ in runs))
    for index, (label, config) in enumerate(runs, 1):
        directory = run_dir(exp_dir, label, config.seed)
        if os.path.exists(os.path.join(directory, EVALUATION_DIR, "offline.json")):
            print(f"[{index}/{len(runs)}] {label} seed {config.seed}: done already, skipped")
            continue
        print(f"[{index}/{len(runs)}] {label} seed {config.seed} -> {directory}")
        os.makedirs(directory, exist_ok=True)
        with open(os.path.join(directory, "config.json"), "w", encoding="utf-8") as f:
            json.dump(to_dict(config), f, indent=1)
        train_and_evaluate(config, directory, exp_dir, resume=launch.resume)
    if jax.process_index() != 0:  # in a multi-host run, process 0 writes the report
        return os.path.join(exp_dir, "results.md")
    return reports.training_report(experiment, labels, exp_dir)
