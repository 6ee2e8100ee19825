"""Runs a named experiment: every (sweep point, arm, seed), then its results table and figures.

Layout under the workdir:

    <workdir>/<experiment>/
        results.md, results.csv, baselines.json, figures/*.png
        <arm>[@<sweep point>]/seed_<k>/
            config.json, metrics.jsonl, tensorboard/, checkpoints/, evaluation/offline.json

A run that has written every file its config asks for (`vla_jax.experiment.resume`) is complete
and is not run again, so an interrupted experiment re-launched with `--resume` only finishes what
is missing, whatever moment the kill came at; without `--resume`, a run directory with
checkpoints but not finished is an error, not overwritten. A run directory keeps the config it
was started with: running it with another is refused unless the keys are allowed
(`--allow-change`), which the run records.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Sequence

from vla_jax.config.overrides import ConfigError
from vla_jax.config.registry import Registry
from vla_jax.experiment import reports
from vla_jax.experiment.config import RunConfig
from vla_jax.experiment.resume import is_finished, record_config
from vla_jax.experiment.results import run_dir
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
    allow_changes: Sequence[str] = ()  # --allow-change: keys a resumed run may change (recorded in the run)


def sweep_label(point: Mapping[str, Any]) -> str:
    """A directory-safe label of a sweep point: `train.lr=1e-4,model.film=true`."""
    return ",".join(f"{k}={v}" for k, v in point.items()).replace("/", "_").replace(" ", "")


def plan(experiment: Experiment, arms: Registry[Arm], sizes: Registry[SizePreset], launch: Launch):
    """Every run of the experiment as (label, RunConfig) in execution order; configs fully resolved."""
    size = sizes.get(launch.size or experiment.size)
    points = list(launch.sweep) or list(experiment.sweep() if experiment.sweep else []) or [{}]
    seeds = launch.seeds if launch.seeds is not None else experiment.seeds
    if seeds < 1:
        raise ConfigError(f"--seeds: {seeds} is not allowed (expected an integer >= 1)")
    both = sorted({key for point in points for key in point} & set(launch.overrides))
    if both:
        raise ConfigError(f"config key '{both[0]}' is given by both --set and the sweep; give it once")
    runs = []
    for point in points:
        for arm_name in experiment.arms:
            label = arm_name + (f"@{sweep_label(point)}" if point else "")
            for seed in range(seeds):
                config = resolve_run_config(experiment, arms.get(arm_name), size, seed, point, launch.overrides)
                runs.append((label, config))
    return runs


def run_experiment(experiment: Experiment, runs: Sequence[tuple[str, RunConfig]], launch: Launch) -> str:
    """Runs what is missing of `plan`'s runs and writes the experiment's report; returns the
    results.md path. An action-space experiment analyses the dataset of its one run's config."""
    # Imported here: the training stack (JAX, the model, the data) is only needed to run.
    import jax

    from vla_jax.experiment.task import train_and_evaluate
    from vla_jax.train.checkpoint import CHECKPOINTS_DIR, complete_steps

    exp_dir = os.path.abspath(os.path.join(launch.workdir, experiment.name))
    try:
        os.makedirs(exp_dir, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"--workdir {launch.workdir}: cannot create {exp_dir} ({err.strerror})") from None
    if not os.access(exp_dir, os.W_OK):
        raise ConfigError(f"--workdir {launch.workdir}: {exp_dir} is not writable")
    if experiment.kind == "action_space":
        return reports.action_space_report(experiment, runs[0][1], exp_dir)
    labels = list(dict.fromkeys(label for label, _ in runs))
    for index, (label, config) in enumerate(runs, 1):
        directory = run_dir(exp_dir, label, config.seed)
        # Raises on a config that differs from the one the run directory records (unless allowed).
        finished = is_finished(config, directory, exp_dir)
        steps = complete_steps(os.path.join(directory, CHECKPOINTS_DIR))
        record_config(directory, config, launch.allow_changes, steps[-1] if steps else 0, finished)
        if finished:
            print(f"[{index}/{len(runs)}] {label} seed {config.seed}: done already, skipped")
            continue
        print(f"[{index}/{len(runs)}] {label} seed {config.seed} -> {directory}")
        train_and_evaluate(config, directory, exp_dir, resume=launch.resume)
    if jax.process_index() != 0:  # in a multi-host run, process 0 writes the report
        return os.path.join(exp_dir, "results.md")
    return reports.training_report(experiment, labels, exp_dir)
