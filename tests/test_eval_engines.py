"""Slow closed-loop checks (run by hand: ``pytest -m slow tests/test_eval_engines.py``):
the same ``evaluate`` on MJX and on the C engine gives the same outcomes for the scripted
teleoperator on the same seeds, and the long-horizon pick-then-pass task switches prompts through the planner."""

import numpy as np
import pytest

from vla_jax.eval.policies import ScriptedPolicy
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.rollout import evaluate

pytestmark = pytest.mark.slow


def test_mjx_and_the_c_engine_give_the_same_outcomes():
    # MJX on the CPU compiles for minutes and steps slowly: two worlds keep it to a few minutes.
    c_engine = evaluate(ScriptedPolicy(), "pick", 2, ("A",), seed=0, config=RolloutConfig(engine="mujoco"))
    mjx = evaluate(ScriptedPolicy(), "pick", 2, ("A",), seed=0, config=RolloutConfig(engine="mjx"))
    np.testing.assert_array_equal(mjx.outcomes.success, c_engine.outcomes.success)
    np.testing.assert_array_equal(mjx.outcomes.failure, c_engine.outcomes.failure)
    # the same control step (MJX keeps time in float32: 5.29998 s for 5.3 s)
    np.testing.assert_array_equal(np.round(mjx.outcomes.end_time * 10), np.round(c_engine.outcomes.end_time * 10))
    assert c_engine.outcomes.success.all()


def test_long_horizon_runs_through_the_planner_switch():
    result = evaluate(ScriptedPolicy(), "pick_then_pass", 8, ("A",), seed=0, config=RolloutConfig(engine="mujoco"))
    # the teleoperator picks every cube (pick alone: 100 %), so every world's prompt switches to
    # passing, after the first second and before the episode ends
    switch, end = result.prompt_switch_time, result.outcomes.end_time
    assert np.all(np.isfinite(switch)) and np.all((switch > 1.0) & (switch < end)), (switch, end)
    # a success needs the pass phase: it comes after the switch (the pass itself is the sim's
    # teleoperator's; 26 of 32 episodes at 16 worlds x A, B when measured)
    assert result.outcomes.success.mean() >= 0.75
