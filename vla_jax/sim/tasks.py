"""The task registry: pick, pass and pick_then_pass with default configs, prompts and the
success / failure criteria (pure JAX, shared by both engines).

Prompts do not name the colour: the robot must read the target from the collaborator's gesture.
``pick_then_pass`` has two prompts; the phase index in the observation says which is current
(the planner switches on hand height, as the paper's did).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from vla_jax.config.overrides import did_you_mean
from vla_jax.control.planner import PASS_PROMPT, PICK_PROMPT  # one wording for data and planner
from vla_jax.sim.scene import CUBE_HALF

# failure codes (State.failure); "none" while running or after success
FAILURES = ("none", "wrong_cube", "dropped", "never_grasped", "timed_out")
NONE, WRONG_CUBE, DROPPED, NEVER_GRASPED, TIMED_OUT = range(len(FAILURES))


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    name: str
    prompts: tuple[str, ...]
    gesture: str  # collaborator script: "point", "palm" or "point_then_palm"
    start_holding: bool  # the robot starts with the target cube in its hand
    episode_s: float  # time limit
    lift_height: float = 0.08  # cube bottom above the table that counts as lifted
    release_distance: float = 0.07  # tool centre to cube that counts as let go
    switch_delay_s: float = 0.3  # collaborator's reaction from lift to offering the palm
    palm_x: tuple[float, float] = (0.56, 0.64)  # where the palm is offered (world x, y ranges)
    palm_y: tuple[float, float] = (-0.12, 0.12)


TASKS = {
    "pick": TaskConfig("pick", (PICK_PROMPT,), "point", False, episode_s=9.0),
    "pass": TaskConfig("pass", (PASS_PROMPT,), "palm", True, episode_s=8.0),
    "pick_then_pass": TaskConfig("pick_then_pass", (PICK_PROMPT, PASS_PROMPT), "point_then_palm", False, episode_s=15.0),
}


def get_task(name: str) -> TaskConfig:
    if name not in TASKS:
        raise ValueError(f"task: unknown task {name!r}, expected one of {sorted(TASKS)}{did_you_mean(name, TASKS)}")
    return TASKS[name]


def lifted(cfg: TaskConfig, cube_pos):
    """Whether each cube [..., 3] has its bottom more than lift_height above the table."""
    return cube_pos[..., 2] - CUBE_HALF > cfg.lift_height


def in_palm(cube_pos, palm_pos, palm_rot, palm_half):
    """Whether the cube centre lies on the offered palm: within its outline, resting on its surface."""
    local = palm_rot.T @ (cube_pos - palm_pos)
    inside = (jnp.abs(local[0]) < palm_half[0] + 0.01) & (jnp.abs(local[1]) < palm_half[1] + 0.01)
    return inside & (local[2] > palm_half[2]) & (local[2] < palm_half[2] + 2 * CUBE_HALF + 0.02)


def evaluate(cfg: TaskConfig, info: dict, cube_pos, tcp_pos, palm_pose, time):
    """(success, failure code, phase, updated progress info) after a step.

    ``info`` carries the progress the criteria need: target index, whether the target / the other
    cube was ever lifted, whether the episode already succeeded, the pick-to-pass switch time.
    """
    target = info["target"]
    target_pos = jnp.where(target == 0, cube_pos[0], cube_pos[1])
    other_pos = jnp.where(target == 0, cube_pos[1], cube_pos[0])
    target_lifted = lifted(cfg, target_pos)
    other_lifted = info["other_lifted"] | lifted(cfg, other_pos)
    ever_lifted = info["target_lifted"] | target_lifted
    on_table = target_pos[2] < CUBE_HALF + 0.01
    let_go = jnp.linalg.norm(tcp_pos - target_pos) > cfg.release_distance
    delivered = in_palm(target_pos, *palm_pose) & let_go
    if cfg.gesture == "point":
        now = target_lifted & ~other_lifted
    elif cfg.gesture == "palm":
        now = delivered
    else:
        now = delivered & ever_lifted & ~other_lifted
    success = info["success"] | now
    holding_phase_over = ever_lifted | cfg.start_holding
    dropped = holding_phase_over & on_table & ~success
    timed_out = time >= cfg.episode_s - 1e-6
    failure = jnp.where(
        success,
        NONE,
        jnp.where(
            other_lifted & (cfg.gesture != "palm"),
            WRONG_CUBE,
            jnp.where(dropped, DROPPED, jnp.where(timed_out & ~holding_phase_over, NEVER_GRASPED, jnp.where(timed_out, TIMED_OUT, NONE))),
        ),
    )
    switch_time = info["switch_time"]
    if cfg.gesture == "point_then_palm":
        switch_time = jnp.where(jnp.isinf(switch_time) & target_lifted, time + cfg.switch_delay_s, switch_time)
    # The prompt switches as soon as the cube is up (the planner's hand-height rule).
    phase = ever_lifted if cfg.gesture == "point_then_palm" else jnp.zeros((), bool)
    progress = dict(info, target_lifted=ever_lifted, other_lifted=other_lifted, success=success, switch_time=switch_time)
    return success, failure, phase.astype(jnp.int32), progress
