"""Slow closed-loop checks (run by hand: ``pytest -m slow tests/test_eval_engines.py``):
the same ``evaluate`` on MJX and on the C engine gives the same outcomes for the scripted
teleoperator on the same seeds, and the long-horizon pick-then-pass task through the planner."""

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


def test_long_horizon_scripted_passes_with_the_planner_switch_before_the_end():
    result = evaluate(ScriptedPolicy(), "pick_then_pass", 8, ("A",), seed=0, config=RolloutConfig(engine="mujoco"))
    won = result.outcomes.success
    assert won.mean() >= 0.95, result.summaries()["all"]
    # every delivered cube was picked first: the planner switched to the pass prompt, before the end
    switch = result.prompt_switch_time[won]
    assert np.all(np.isfinite(switch)) and np.all(switch < result.outcomes.end_time[won])
