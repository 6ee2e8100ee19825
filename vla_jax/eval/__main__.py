"""Closed-loop evaluation of a training run: ``python -m vla_jax.eval --checkpoint RUN_DIR
[--step N] [--out DIR] [--set KEY=VALUE ...]``.

The defaults are the run's own (its task, its training and held-out collaborators, its recording
resolution, its ``eval.closed_loop``); ``--set`` changes fields of ``ClosedLoopConfig``
(``--set n_worlds=32 --set tasks=pick_then_pass --set rollout.videos=2
--set rollout.chunking.mode=ensemble``). Writes ``closed_loop.json`` (vla_jax/eval/results.py's
columns), ``closed_loop_outcomes.csv`` (every episode's outcome), ``closed_loop.md`` (success with Wilson intervals per task and collaborator) and the
videos under ``--out`` (default ``RUN_DIR/evaluation``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from vla_jax.config.overrides import apply_overrides, parse_assignments
from vla_jax.eval.closed_loop import evaluate_tasks, write_closed_loop
from vla_jax.eval.config import checkpoint_closed_loop
from vla_jax.eval.curve import write_curve
from vla_jax.eval.policies import TrainedPolicy
from vla_jax.eval.results import format_table
from vla_jax.inference.checkpoint_policy import CheckpointPolicy, checkpoints_directory, read_meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a training run's directory (or its checkpoints/)")
    parser.add_argument("--step", default=None,
                        help="checkpoint step (default: the latest); several, comma-separated, evaluate each "
                             "on the same episodes into OUT/step_<N>/ and write the learning curve into OUT")
    parser.add_argument("--out", default=None, help="where results and videos go (default: RUN_DIR/evaluation)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a ClosedLoopConfig field, e.g. --set n_worlds=32")
    args = parser.parse_args(argv)
    try:
        steps = [int(s) for s in args.step.split(",")] if args.step else [None]
    except ValueError:
        parser.error(f"--step: expected a step number or comma-separated step numbers, got {args.step!r}")
    checkpoints = checkpoints_directory(args.checkpoint)
    out = args.out or os.path.join(os.path.dirname(checkpoints), "evaluation")
    by_step = {}
    for step in steps:
        step_out = out if len(steps) == 1 else os.path.join(out, f"step_{step}")
        by_step[step] = _evaluate_step(checkpoints, step, step_out, args.overrides)
    if len(steps) > 1:
        print("\n".join(write_curve(out, by_step, f"{os.path.relpath(os.path.dirname(checkpoints), os.path.dirname(os.path.dirname(os.path.dirname(checkpoints))))}: closed loop against training steps")))
    return 0


def _evaluate_step(checkpoints: str, step: int | None, out: str, overrides: list[str]):
    meta = read_meta(checkpoints, step)
    name = meta["serving"]["name"]
    config = checkpoint_closed_loop(meta)
    rollout = dataclasses.replace(config.rollout, video_dir=config.rollout.video_dir or os.path.join(out, "videos"))
    config = dataclasses.replace(config, n_worlds=config.n_worlds or 8, rollout=rollout)  # 8: a run that had it off
    config = apply_overrides(config, parse_assignments(overrides))
    policy = TrainedPolicy(CheckpointPolicy.load(checkpoints, step=step), name=name)
    results = evaluate_tasks(policy, config, progress=True)
    tables = [f"### {result.task}\n\n{format_table({name: result.summaries()})}" for result in results]
    print("\n".join(tables), flush=True)
    write_closed_loop(out, results)
    with open(os.path.join(out, "closed_loop.md"), "w", encoding="utf-8") as f:
        f.write(f"Closed loop, {config.n_worlds} worlds per collaborator, seed {config.seed}.\n\n" + "\n".join(tables))
    return results


if __name__ == "__main__":
    raise SystemExit(main())
