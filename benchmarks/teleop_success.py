"""Measure the scripted teleoperator's success rate per task and collaborator (C MuJoCo, batched).

    python benchmarks/teleop_success.py --episodes 40 --out runs/teleop_success.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import numpy as np

from vla_jax.sim import collaborator, tasks
from vla_jax.sim.env import make_env
from vla_jax.sim.teleop import Teleop


def measure(task: str, collaborator_name: str, episodes: int, seed: int) -> dict:
    env = make_env(task, collaborator_name, "mujoco")
    teleop = Teleop(env)
    keys = jax.random.split(jax.random.key(seed), episodes)
    state = env.reset(keys)
    params = teleop.init(jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys), state)
    for _ in range(int(round(env.task.episode_s / env.control_dt))):
        state = env.step(state, teleop(params, state))
    failures = np.bincount(np.asarray(state.failure), minlength=len(tasks.FAILURES))
    return {
        "success_rate": float(np.asarray(state.success).mean()),
        "episodes": episodes,
        "failures": {name: int(n) for name, n in zip(tasks.FAILURES[1:], failures[1:])},
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="*", default=list(tasks.TASKS))
    parser.add_argument("--collaborators", nargs="*", default=list(collaborator.IDENTITIES))
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args()
    results = {}
    for task in args.tasks:
        for name in args.collaborators:
            start = time.time()
            results[f"{task}/{name}"] = measure(task, name, args.episodes, args.seed)
            print(task, name, results[f"{task}/{name}"], f"{time.time() - start:.0f}s", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
