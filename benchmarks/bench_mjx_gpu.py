"""MJX physics throughput of our scene batched over many worlds on the accelerator.

    python benchmarks/bench_mjx_gpu.py --worlds 1024 4096 --out mjx.json

One timed call is one policy step of `vla_jax.sim.env.Env(engine="mjx")` (IK controller, then
`nstep` MJX physics steps, then the task logic) for W worlds, all in one jitted, vmapped
program; the action holds each world's measured tool pose and hand joints. Physics steps/s =
W * nstep / seconds per policy step. `--cpu-worlds` adds C MuJoCo's batched rollout on the
machine's CPU cores through the same Env, for the comparison.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from benchmarks.harness import environment, jax_device_info, time_calls, write_json
from vla_jax.sim.env import Env


def bench_engine(engine: str, worlds: int, args) -> dict:
    start = time.perf_counter()
    env = Env("pick", "A", engine)
    state = env.reset(jax.random.split(jax.random.key(0), worlds))
    action = state.obs["proprio"]
    jax.block_until_ready(env.step(state, action))  # compiles
    setup_s = time.perf_counter() - start
    holder = {"state": state}

    def one_step():
        holder["state"] = env.step(holder["state"], action)
        return holder["state"].obs["proprio"]

    timing = time_calls(one_step, jax.block_until_ready, warmup=args.warmup, iters=args.iters,
                        desc=f"{engine} {worlds} worlds")
    proprio = np.asarray(holder["state"].obs["proprio"])
    steps = worlds * env.nstep / timing["median_s"]
    print(f"sim engine={engine} worlds={worlds}  {1e3 * timing['median_s']:.1f} ms/policy step  "
          f"{steps / 1e6:.3f} M physics steps/s  setup {setup_s:.0f} s")
    return {"engine": engine, "worlds": worlds, "nstep": env.nstep, "setup_s": setup_s, **timing,
            "policy_steps_per_s": worlds / timing["median_s"], "physics_steps_per_s": steps,
            "finite": bool(np.isfinite(proprio).all())}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="*", default=[1024, 4096])
    parser.add_argument("--cpu-worlds", type=int, nargs="*", default=[])
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    record = environment({"benchmark": "mjx", **jax_device_info(), "cpu_count": os.cpu_count()})
    record["results"] = [bench_engine("mjx", w, args) for w in args.worlds]
    record["results"] += [bench_engine("mujoco", w, args) for w in args.cpu_worlds]
    write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()
