"""The paper's rule-based high-level planner: pick first, then pass once the hand is lifted.

Paper, "Inference Pipeline": the planner "monitors the vertical position of the robotic hand, and
once a threshold height is exceeded -- indicating that the pickup is complete -- it automatically
switches the text prompt from a pickup command to a passing command". The teleoperator always
lifts the hand after a pick, which is what makes height a reliable signal.

We add one condition the paper leaves implicit: the switch needs a grasp at the moment the hand
is above the threshold. Without it, a hand that starts (or passes) above the threshold before
reaching the cube would skip the pick. A robot with no grasp signal passes ``grasped=True``, which
gives the paper's height-only rule. The switch is one-way for the episode.

numpy only: the robot-side client imports this module and must not need JAX. Batched over W
worlds (arrays of shape [W]) so the batched closed-loop evaluation uses the same code; a single
robot is W = 1.
"""

from __future__ import annotations

import dataclasses

import numpy as np

PICK_PROMPT = "pick up the cube the person is pointing at"
PASS_PROMPT = "pass the cube to the person"

PHASE_PICK = 0
PHASE_PASS = 1


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Thresholds and prompts of the pick-then-pass planner.

    lift_height: end-effector (tool centre point) height in metres, world frame (z up, the table
      top at z = 0), above which a grasped cube counts as picked up. The default sits between
      the grasp height (the cube's centre, 0.025 m) and where the scripted teleoperator lifts
      the hand after every pick (0.26 m, ``vla_jax.sim.teleop.LIFT_Z``), with margin both ways.
    """

    pick_prompt: str = PICK_PROMPT
    pass_prompt: str = PASS_PROMPT
    lift_height: float = 0.18

    def __post_init__(self):
        if not np.isfinite(self.lift_height):
            raise ValueError(f"PlannerConfig.lift_height must be a finite height in metres, got {self.lift_height}")
        if not self.pick_prompt or not self.pass_prompt:
            raise ValueError("PlannerConfig.pick_prompt and pass_prompt must be non-empty strings")

    @property
    def prompts(self) -> tuple[str, str]:
        """The prompts indexed by phase (PHASE_PICK, PHASE_PASS)."""
        return (self.pick_prompt, self.pass_prompt)


@dataclasses.dataclass(frozen=True)
class PlannerState:
    """Per-world planner phase.

    phase: int8 [W], PHASE_PICK or PHASE_PASS.
    switch_step: int32 [W], the update index at which the world switched to passing; -1 before.
    step: number of updates so far (shared by all worlds, which step in lockstep).
    """

    phase: np.ndarray
    switch_step: np.ndarray
    step: int = 0


def initial_state(n_worlds: int = 1) -> PlannerState:
    """Every world starts with the pick prompt."""
    if n_worlds < 1:
        raise ValueError(f"initial_state: n_worlds must be >= 1, got {n_worlds}")
    return PlannerState(
        phase=np.full((n_worlds,), PHASE_PICK, np.int8),
        switch_step=np.full((n_worlds,), -1, np.int32),
    )


def prompts(config: PlannerConfig, state: PlannerState) -> list[str]:
    """The prompt each world should be given now, [W] strings."""
    return [config.prompts[int(p)] for p in state.phase]


def update(
    config: PlannerConfig,
    state: PlannerState,
    ee_height: np.ndarray | float,
    grasped: np.ndarray | bool,
) -> tuple[PlannerState, list[str]]:
    """One planner tick: switch pick -> pass where the hand is grasping and above the threshold.

    ee_height: [W] (or a scalar for W = 1), hand height in metres, world z.
    grasped: [W] bool (or a scalar), whether the hand holds the cube now.
    Returns the new state and the [W] prompts to use for this tick's policy query.
    """
    n_worlds = state.phase.shape[0]
    height = np.broadcast_to(np.asarray(ee_height, np.float64), (n_worlds,))
    holding = np.broadcast_to(np.asarray(grasped, bool), (n_worlds,))
    if not np.all(np.isfinite(height)):
        raise ValueError(f"planner.update: ee_height must be finite metres, got {height}")
    switch = (state.phase == PHASE_PICK) & holding & (height > config.lift_height)
    new_state = PlannerState(
        phase=np.where(switch, PHASE_PASS, state.phase).astype(np.int8),
        switch_step=np.where(switch, state.step, state.switch_step).astype(np.int32),
        step=state.step + 1,
    )
    return new_state, prompts(config, new_state)
