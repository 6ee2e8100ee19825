"""Throughput of the closed loop: worlds x control steps per second, split into rendering, policy
and physics, for a `small` model on the CPU (C MuJoCo engine).

    python benchmarks/bench_eval.py --worlds 8 32 --steps 32 --out runs/bench_eval.json

The policy is a randomly initialised `small` VLA served through the trained-checkpoint path
(`CheckpointPolicy`: training transforms, the model, the action codec), reading two cameras
(the `small` preset's count; default its hand_left + front) rendered at its recording size (64 px,
resized to the model's 32);
its weights do not change its cost. Dataset statistics for the codec come from random actions.
Each batch size is warmed up first (compiling the environment step and the model is not
counted). Two chunk schedules: open loop over the whole chunk (one query per K = 16 steps, the
default) and ACT temporal ensembling with a query every step (the most expensive).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede the first mujoco import

import jax
import numpy as np

from vla_jax.actions.codec import ActionCodec, compact_actions, fit_pca
from vla_jax.actions.normalize import NormStats
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.data.tokenizer import ByteTokenizer
from vla_jax.data.transforms import ObservationTransform
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.policies import TrainedPolicy
from vla_jax.eval.rollout import evaluate
from vla_jax.inference.checkpoint_policy import CheckpointPolicy
from vla_jax.models import sizes, vla
from vla_jax.rig import CAMERAS


def random_stats(seed: int = 0, frames: int = 512) -> dict:
    """Dataset statistics of random raw actions (the codec's cost does not depend on their values)."""
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=(frames, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    states = np.concatenate([rng.normal(size=(frames, 3)), quat, rng.normal(size=(frames, 16))], -1).astype(np.float32)
    actions = states + np.concatenate([0.01 * rng.normal(size=(frames, 3)), np.zeros((frames, 4)), 0.05 * rng.normal(size=(frames, 16))], -1).astype(np.float32)
    actions[:, 3:7] = states[:, 3:7]
    pca = fit_pca(actions[:, 7:])
    compact = np.asarray(compact_actions(actions, states, pca))
    return {"compact_action": NormStats.compute(compact).to_json(), "hand_pca": pca.to_json(),
            "raw_action": NormStats.compute(actions).to_json(), "proprio": NormStats.compute(states).to_json()}


def small_policy(cameras: tuple[str, ...], seed: int = 0) -> TrainedPolicy:
    config = sizes.get_config("small")
    params = vla.init(jax.random.key(seed), config)
    codec = ActionCodec.from_stats(random_stats(seed), "compact", config.action_dim - 6)
    transform = ObservationTransform(config.image_size, 48, ByteTokenizer())  # the pick prompt is 43 byte tokens
    return TrainedPolicy(CheckpointPolicy(config, params, codec, transform, cameras, "small"), name="small")


def measure(policy, n_worlds: int, steps: int, chunking: ChunkingConfig, render_size: int) -> dict:
    config = RolloutConfig(engine="mujoco", chunking=chunking, max_steps=steps, render_size=render_size)
    evaluate(policy, "pick", n_worlds, ("A",), seed=1, config=RolloutConfig(engine="mujoco", chunking=chunking, max_steps=2, render_size=render_size))
    start = time.perf_counter()
    result = evaluate(policy, "pick", n_worlds, ("A",), seed=0, config=config)
    wall = time.perf_counter() - start
    timing = result.timing
    world_steps = timing["world_steps"]
    return {
        "worlds": n_worlds,
        "chunking": f"{chunking.mode}" + (f"/every {chunking.query_every}" if chunking.mode == "ensemble" else "/whole chunk"),
        "control_steps": int(timing["control_steps"]),
        "wall_s": wall,
        "world_steps_per_s": world_steps / wall,
        "render_ms_per_world_step": 1e3 * timing["render_s"] / world_steps,
        "policy_ms_per_world_step": 1e3 * timing["policy_s"] / world_steps,
        "physics_ms_per_world_step": 1e3 * timing["physics_s"] / world_steps,
        "other_ms_per_world_step": 1e3 * (wall - timing["render_s"] - timing["policy_s"] - timing["physics_s"]) / world_steps,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=int, nargs="+", default=[8, 32])
    parser.add_argument("--steps", type=int, default=32, help="control steps measured per batch size (after warm-up)")
    parser.add_argument("--render-size", type=int, default=64)
    parser.add_argument("--cameras", nargs="+", default=["hand_left", "front"], choices=CAMERAS)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench_eval.json"))
    args = parser.parse_args()
    policy = small_policy(tuple(args.cameras))
    schedules = [ChunkingConfig(mode="open_loop"), ChunkingConfig(mode="ensemble", query_every=1)]
    rows = []
    for n_worlds in args.worlds:
        for chunking in schedules:
            row = measure(policy, n_worlds, args.steps, chunking, args.render_size)
            rows.append(row)
            print(json.dumps(row), flush=True)
    report = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "load_avg": os.getloadavg(),
              "render_size": args.render_size, "cameras": args.cameras, "model": "small", "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
