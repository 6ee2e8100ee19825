"""Closed-loop success of the ceiling and floor policies per task and collaborator (C MuJoCo).

    python benchmarks/eval_baselines.py --worlds 16 --tasks pick pass pick_then_pass \
        --collaborators A B [--stats DATASET/stats.json] --out runs/eval_baselines

Writes ``baselines.md`` (success with its Wilson 95 % interval per collaborator, time to success,
failure counts) and ``baselines.json`` (the flat column schema of ``vla_jax.eval.results``) under
``--out``, with one tiled video per (policy, task, collaborator). The mean-action baseline needs
a dataset's statistics (``--stats``); ``--policies`` picks which of the three run.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede the first mujoco import

from vla_jax.data.stats import read_stats
from vla_jax.eval.policies import HoldStillPolicy, MeanActionPolicy, ScriptedPolicy
from vla_jax.eval.results import format_table
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.rollout import evaluate


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", default=["pick", "pass", "pick_then_pass"])
    parser.add_argument("--collaborators", nargs="+", default=["A", "B"])
    parser.add_argument("--policies", nargs="+", default=["scripted", "hold_still", "mean_action"],
                        choices=["scripted", "hold_still", "mean_action"])
    parser.add_argument("--stats", type=pathlib.Path, default=None, help="a dataset's stats.json (or its folder)")
    parser.add_argument("--videos", type=int, default=1, help="videos per (policy, task, collaborator)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/eval_baselines"))
    args = parser.parse_args()
    if "mean_action" in args.policies and args.stats is None:
        parser.error("the mean_action baseline needs --stats (a dataset's stats.json)")
    make = {"scripted": ScriptedPolicy, "hold_still": HoldStillPolicy, "mean_action": lambda: MeanActionPolicy(read_stats(args.stats))}
    policies = [make[name]() for name in args.policies]
    config = RolloutConfig(engine="mujoco", videos=args.videos, video_dir=str(args.out / "videos"), render_size=128)
    tables, metrics = [], {}
    for task in args.tasks:
        rows = {}
        for policy in policies:
            start = time.perf_counter()
            result = evaluate(policy, task, args.worlds, tuple(args.collaborators), args.seed, config, progress=True)
            rows[policy.name] = result.summaries()
            metrics.update(result.metrics(prefix=policy.name))
            print(f"{task} {policy.name}: {result.summaries()['all']} ({time.perf_counter() - start:.0f} s)", flush=True)
        tables.append(f"### {task}\n\n{format_table(rows)}")
    args.out.mkdir(parents=True, exist_ok=True)
    header = f"Closed-loop baselines, {args.worlds} worlds per collaborator, seed {args.seed}, C MuJoCo.\n\n"
    (args.out / "baselines.md").write_text(header + "\n".join(tables))
    (args.out / "baselines.json").write_text(json.dumps(metrics, indent=1))


if __name__ == "__main__":
    main()
