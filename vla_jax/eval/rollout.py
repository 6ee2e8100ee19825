"""Closed-loop evaluation: a policy drives a batch of simulated worlds, per task and collaborator.

At the policy rate (10 Hz, the rate of the training data) each world is rendered from the cameras
the policy reads, its observation is built (images, raw proprio history H oldest first padded by
repeating the first frame as the loader does, the current prompt), the policy returns decoded raw
chunks [W, K, 23], and the chunk broker turns chunks into one command per control step: open loop
for k steps (default the whole chunk) or ACT temporal ensembling (``vla_jax.control.chunking``).
The batched physics then advances one control step. A world that finishes (success, or a failure
of the task's criteria) is frozen in the results at that step; it keeps stepping with the batch
but no longer counts. Same seed, same episodes, same results.

Two-prompt tasks (``pick_then_pass``) get their prompt from the paper's rule-based planner
(``vla_jax.control.planner``, the one the server uses): it starts with the pick prompt and
switches to the pass prompt once the tool centre rises above ``planner.lift_height`` while the
hand holds a cube. The grasp signal here is geometric: a cube centre within ``grasp_distance`` of
the tool centre (the tool centre point *is* the held cube's centre, hand.py).

The physics engine is the one ``evaluate`` is given, by default MJX on a GPU and MuJoCo's C engine
on the CPU (where MJX is far slower); everything else is the same code.
"""

from __future__ import annotations

import dataclasses
import time
import zlib

import jax
import numpy as np
import tqdm

from vla_jax.control.robot import RobotLoop
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.policies import Policy
from vla_jax.eval.results import Outcomes, flat_metrics, summaries
from vla_jax.eval.video import tile_views, write_mp4
from vla_jax.rig import CAMERAS, RAW_DIM
from vla_jax.sim import tasks
from vla_jax.sim.env import Env, State, make_env
from vla_jax.sim.render import SceneRenderer


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Outcomes of every episode, where the time went, and the videos written."""

    task: str
    policy: str
    outcomes: Outcomes
    prompt_switch_time: np.ndarray  # float [W total], simulated s of the planner's switch; NaN if none
    timing: dict[str, float]  # reset_s, render_s, policy_s, physics_s, control_steps, world_steps
    videos: tuple[str, ...]

    def summaries(self):
        return summaries(self.outcomes)

    def metrics(self, prefix: str = "") -> dict[str, float]:
        return flat_metrics(self.task, self.outcomes, prefix)


def default_engine() -> str:
    return "mjx" if jax.default_backend() == "gpu" else "mujoco"


def episode_keys(seed: int, collaborator_name: str, n_worlds: int) -> jax.Array:
    """Keys [W] of the episodes of one collaborator: a pure function of (seed, name, W index)."""
    base = jax.random.fold_in(jax.random.key(seed), zlib.crc32(collaborator_name.encode()) & 0x7FFFFFFF)
    return jax.random.split(base, n_worlds)


def planner_inputs(proprio: np.ndarray, cube_pos: np.ndarray, grasp_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """The planner's signals from an observation: tool-centre height [W] (world z, metres) and
    whether a cube centre lies within grasp_distance of the tool centre [W].

    proprio: raw states [W, 23] (tool position first); cube_pos: [W, C, 3].
    """
    tool = proprio[:, None, :3]
    grasped = np.min(np.linalg.norm(cube_pos - tool, axis=-1), axis=-1) < grasp_distance
    return proprio[:, 2], grasped


def render(renderer: SceneRenderer, env: Env, state: State, worlds, cameras) -> np.ndarray:
    """uint8 [len(worlds), N, R, R, 3] of the chosen worlds and cameras."""
    qpos, mocap_pos, mocap_quat = env.scene_pose(state)
    frames = []
    for w in worlds:
        renderer.set_pose(qpos[w], mocap_pos[w], mocap_quat[w])
        frames.append(renderer.render_cameras(cameras))
    return np.stack(frames)


class _Clock:
    """Accumulates seconds per part of the loop."""

    def __init__(self):
        self.seconds = {"reset_s": 0.0, "render_s": 0.0, "policy_s": 0.0, "physics_s": 0.0}

    def timed(self, part, fn, *args):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        self.seconds[part] += time.perf_counter() - start
        return out


def _rollout(policy: Policy, env: Env, keys: jax.Array, n_real: int, first_world: int, config: RolloutConfig,
             clock: _Clock, video_stem: str, progress: bool):
    """Runs one batch of episodes, of which the first ``n_real`` count (the rest pad the batch to
    its fixed shape) and the first is world ``first_world`` of the collaborator's; returns
    (Outcomes fields, switch times, control steps, videos) of the real worlds."""
    n_worlds = keys.shape[0]
    dt = env.control_dt
    two_prompts = len(env.task.prompts) > 1
    if two_prompts and tuple(env.task.prompts) != config.planner.prompts:
        raise ValueError(f"RolloutConfig.planner: prompts {config.planner.prompts} differ from task {env.task.name!r}'s {env.task.prompts}")
    state = clock.timed("reset_s", env.reset, keys)
    policy.reset(env, jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys), state)
    # One-prompt tasks keep their prompt; two-prompt tasks take the planner's.
    robot = RobotLoop(n_worlds, policy.chunk, RAW_DIM, policy.proprio_history, config.chunking, config.planner,
                      prompt=None if two_prompts else env.task.prompts[0])
    renderer = SceneRenderer(env.model, config.render_size, config.render_size) if policy.cameras or config.videos else None
    video_worlds = list(range(min(max(config.videos - first_world, 0), n_real)))
    frames = {w: [] for w in video_worlds}

    # Padding worlds are not rendered (rendering is the loop's dearest part): they get the last real
    # world's images, which keeps the policy's batch shape; their actions are dropped.
    padded = np.minimum(np.arange(n_worlds), n_real - 1)

    def chunks(history, prompts):
        images = clock.timed("render_s", render, renderer, env, state, range(n_real), policy.cameras)[padded] if policy.cameras else None
        observations = {
            "images": {c: images[:, i] for i, c in enumerate(policy.cameras)} if policy.cameras else {},
            "proprio": history,
            "prompt": prompts,
            "sim": state,
        }
        return clock.timed("policy_s", policy, observations)

    finished = np.zeros(n_worlds, bool)
    success = np.zeros(n_worlds, bool)
    failure = np.zeros(n_worlds, np.int32)
    end_time = np.zeros(n_worlds)
    n_steps = config.max_steps or int(round(env.task.episode_s / dt))
    step = 0
    desc = f"{env.task.name}/{env.identity.name} worlds {first_world}-{first_world + n_real - 1}"
    for step in tqdm.trange(n_steps, desc=desc, disable=not progress, leave=False):
        proprio = np.asarray(state.obs["proprio"], np.float32)
        height, grasped = planner_inputs(proprio, np.asarray(state.obs["cube_pos"]), config.grasp_distance)
        action = robot.step(proprio, height, grasped, chunks)
        if video_worlds:
            views = clock.timed("render_s", render, renderer, env, state, video_worlds, CAMERAS)
            for w, view in zip(video_worlds, views):
                phase = ("", " pick", " pass")[int(robot.planner_state.phase[w]) + 1 if two_prompts else 0]
                frames[w].append(tile_views(view, f"{env.task.name} {env.identity.name} world {first_world + w} t={step * dt:.1f}s{phase}"))
        state = clock.timed("physics_s", env.step, state, action)
        done = np.asarray(state.done)
        newly = done & ~finished
        success[newly] = np.asarray(state.success)[newly]
        failure[newly] = np.asarray(state.failure)[newly]
        end_time[newly] = np.asarray(state.obs["time"])[newly]
        finished |= done
        if finished[:n_real].all():
            break
    # Worlds still running when max_steps cut the rollout short count as timed out.
    failure[~finished] = tasks.TIMED_OUT
    end_time[~finished] = np.asarray(state.obs["time"])[~finished]
    plan = robot.planner_state
    switch = np.where(plan.switch_step >= 0, plan.switch_step * dt, np.nan) if two_prompts else np.full(n_worlds, np.nan)
    videos = []
    for w in video_worlds:
        outcome = "success" if success[w] else tasks.FAILURES[failure[w]]
        videos.append(write_mp4(f"{video_stem}_world{first_world + w}_{outcome}.mp4", frames[w], 1.0 / dt))
    if renderer is not None:
        renderer.close()
    real = slice(0, n_real)
    return success[real], failure[real], end_time[real], switch[real], step + 1, videos


def evaluate(
    policy: Policy,
    task: str,
    n_worlds: int,
    collaborators: tuple[str, ...] = ("A",),
    seed: int = 0,
    config: RolloutConfig = RolloutConfig(),
    progress: bool = False,
) -> EvalResult:
    """Rolls out ``n_worlds`` episodes of ``task`` per collaborator and scores them."""
    if n_worlds < 1 or not collaborators:
        raise ValueError(f"evaluate: need n_worlds >= 1 and at least one collaborator, got {n_worlds}, {collaborators}")
    engine = default_engine() if config.engine == "auto" else config.engine
    clock = _Clock()
    parts, switches, videos = [], [], []
    control_steps = 0
    group = config.world_batch or n_worlds
    world_steps = 0
    for name in collaborators:
        env = make_env(task, name, engine)
        stem = f"{config.video_dir}/{policy.name}_{task}_{name}" if config.video_dir else ""
        keys = episode_keys(seed, name, n_worlds)
        for first in range(0, n_worlds, group):
            n_real = min(group, n_worlds - first)
            # Padding worlds repeat the group's last key: valid episodes, simulated and dropped.
            batch = keys[np.minimum(np.arange(first, first + group), n_worlds - 1)]
            success, failure, end_time, switch, steps, written = _rollout(
                policy, env, batch, n_real, first, config, clock, stem, progress)
            parts.append(Outcomes(success, failure, end_time, np.full(n_real, name)))
            switches.append(switch)
            videos.extend(written)
            control_steps += steps
            world_steps += steps * group
    timing = dict(clock.seconds, control_steps=float(control_steps), world_steps=float(world_steps))
    return EvalResult(task, policy.name, Outcomes.concatenate(parts), np.concatenate(switches), timing, tuple(videos))
