"""The simulator as a robot: ``python -m vla_jax.eval.demo --checkpoint DIR [--out FILE.mp4] [--set KEY=VALUE]``.

Starts the model host on a free loopback port, connects the simulated rig through the same
client a real robot would use (``RobotInterface``: proprio history, planner, chunk broker), and
runs the long-horizon pick-then-pass episode: the planner starts with the pick prompt and
switches to the pass prompt once the grasped cube has been lifted above its threshold. Every
control step renders the four cameras, sends them through the socket when a chunk is due, and
writes a tiled frame (the four views, the current prompt, the round trip) to an mp4 video, with
the evaluation's own tiling and writer (``vla_jax.eval.video``).

The defaults are the checkpoint's own closed-loop evaluation (``eval.closed_loop.rollout``: how
chunks are played, the planner, the grasp distance, the recordings' camera resolution), so the
demo plays the model as its evaluation scored it.

The simulated robot's grasp sensor is the evaluation's (``vla_jax.eval.rollout.planner_inputs``):
a cube centre within ``grasp_distance`` of the tool centre point. Fields of ``DemoConfig`` are changed with ``--set``
(``--set chunking.mode=open_loop --set seed=2``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from vla_jax.config.overrides import apply_overrides, parse_assignments
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.control.planner import PlannerConfig
from vla_jax.eval.config import RolloutConfig, checkpoint_closed_loop
from vla_jax.eval.rollout import planner_inputs
from vla_jax.eval.video import tile_views, write_mp4
from vla_jax.inference.checkpoint_policy import CheckpointPolicy, read_meta
from vla_jax.inference.policy import StagedPolicy
from vla_jax.rig import CAMERAS
from vla_jax.serve.client import PolicyClient, RobotInterface
from vla_jax.serve.server import PolicyServer, ServerLimits, ServerThread
from vla_jax.sim import tasks
from vla_jax.sim.env import make_env
from vla_jax.sim.render import SceneRenderer, render_states


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    task: str = "pick_then_pass"
    collaborator: str = "A"
    seed: int = 0
    camera_size: int = 128  # rendered frame side; the server resizes to the model's resolution
    grasp_distance: float = 0.05  # metres, cube centre to tool centre point, that counts as grasped
    max_steps: int = 0  # control steps; 0 = the task's time limit
    video_fps: float = 10.0
    chunking: ChunkingConfig = ChunkingConfig()
    planner: PlannerConfig = PlannerConfig()

    @classmethod
    def from_rollout(cls, rollout: RolloutConfig) -> "DemoConfig":
        """The demo of a run whose closed-loop evaluation is ``rollout``: its chunking, planner,
        grasp distance and render size."""
        return cls(camera_size=rollout.render_size, grasp_distance=rollout.grasp_distance, chunking=rollout.chunking,
                   planner=rollout.planner)


def run_demo(policy: StagedPolicy, config: DemoConfig, video_path: str) -> dict:
    """One episode through the socket; writes the video and returns the episode's summary."""
    env = make_env(config.task, config.collaborator, "mujoco")
    renderer = SceneRenderer(env.model, config.camera_size, config.camera_size)
    max_steps = config.max_steps or int(round(env.task.episode_s / env.control_dt))
    state = env.reset(jax.random.split(jax.random.key(config.seed), 1))
    video = []
    limits = ServerLimits(max_clients=1, max_worlds=1)
    with ServerThread(PolicyServer(policy, limits, port=0)) as server, PolicyClient(server.uri) as client:
        robot = RobotInterface(client, config.chunking, config.planner)
        for t in tqdm(range(max_steps), desc="demo"):
            frames = render_states(env, state, renderer)  # uint8 [1, 4, R, R, 3]
            proprio = np.asarray(state.obs["proprio"], np.float32)  # [1, 23]
            height, grasped = planner_inputs(proprio, np.asarray(state.obs["cube_pos"]), config.grasp_distance)
            action = robot.step({c: frames[:, i] for i, c in enumerate(CAMERAS)}, proprio, height, grasped)
            video.append(tile_views(frames[0], f"t={t * env.control_dt:4.1f}s {robot.loop.prompts[0]} "
                                               f"| {robot.timings[-1]['roundtrip_ms']:.0f} ms"))
            state = env.step(state, jnp.asarray(action))
            if bool(state.done[0]):
                break
    write_mp4(video_path, video, config.video_fps)
    renderer.close()
    roundtrips = np.array([timing["roundtrip_ms"] for timing in robot.timings])
    return {
        "task": config.task, "collaborator": config.collaborator, "seed": config.seed,
        "success": bool(state.success[0]), "failure": tasks.FAILURES[int(state.failure[0])],
        "steps": t + 1, "policy_queries": len(robot.timings),
        "pass_prompt_from_step": int(robot.loop.planner_state.switch_step[0]),
        "roundtrip_ms": {"p50": float(np.percentile(roundtrips, 50)), "max": float(roundtrips.max())},
        "video": os.path.abspath(video_path), "config": dataclasses.asdict(config),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.eval.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--out", default="runs/demo/pick_then_pass.mp4", help="the video; the summary goes beside it as .json")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    rollout = checkpoint_closed_loop(read_meta(args.checkpoint)).rollout
    config = apply_overrides(DemoConfig.from_rollout(rollout), parse_assignments(args.overrides))
    summary = run_demo(CheckpointPolicy.load(args.checkpoint), config, args.out)
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=2))


if __name__ == "__main__":
    main()
