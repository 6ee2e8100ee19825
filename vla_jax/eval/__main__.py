"""Closed-loop evaluation of a training run: ``python -m vla_jax.eval --checkpoint RUN_DIR
[--step N] [--out DIR] [--set KEY=VALUE ...]``.

The defaults are the run's own (its task, its training and held-out collaborators, its recording
resolution, its ``eval.closed_loop``); ``--set`` changes fields of ``ClosedLoopConfig``
(``--set n_worlds=32 --set tasks=pick_then_pass --set rollout.videos=2
--set rollout.chunking.mode=ensemble``). Writes ``closed_loop.json`` (vla_jax/eval/results.py's
columns), ``closed_loop.md`` (success with Wilson intervals per task and collaborator) and the
videos under ``--out`` (default ``RUN_DIR/evaluation``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede the first mujoco import

from vla_jax.config.overrides import apply_overrides, parse_assignments
from vla_jax.eval.policies import TrainedPolicy
from vla_jax.eval.results import format_table
from vla_jax.eval.rollout import evaluate
from vla_jax.serve.checkpoint_policy import CheckpointPolicy, checkpoints_directory, run_config
from vla_jax.train.vla_task import closed_loop_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a training run's directory (or its checkpoints/)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--out", default=None, help="where results and videos go (default: RUN_DIR/evaluation)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a ClosedLoopConfig field, e.g. --set n_worlds=32")
    args = parser.parse_args(argv)
    checkpoints = checkpoints_directory(args.checkpoint)
    run = run_config(checkpoints, args.step)
    out = args.out or os.path.join(os.path.dirname(checkpoints), "evaluation")
    config = closed_loop_config(run)
    rollout = dataclasses.replace(config.rollout, video_dir=config.rollout.video_dir or os.path.join(out, "videos"))
    config = dataclasses.replace(config, n_worlds=config.n_worlds or 8, rollout=rollout)  # 8: a run that had it off
    config = apply_overrides(config, parse_assignments(args.overrides))
    policy = TrainedPolicy(CheckpointPolicy.load(checkpoints, step=args.step), name=run.arm)
    metrics, tables = {}, []
    for task in config.tasks:
        result = evaluate(policy, task, config.n_worlds, config.collaborators, config.seed, config.rollout, progress=True)
        metrics.update(result.metrics())
        tables.append(f"### {task}\n\n{format_table({run.arm: result.summaries()})}")
        print(tables[-1], flush=True)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "closed_loop.json"), "w", encoding="utf-8") as f:
        json.dump(metrics, f, indent=1)
    with open(os.path.join(out, "closed_loop.md"), "w", encoding="utf-8") as f:
        f.write(f"Closed loop, {config.n_worlds} worlds per collaborator, seed {config.seed}.\n\n" + "\n".join(tables))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
