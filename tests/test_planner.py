"""The pick-then-pass planner switches exactly when a grasped hand crosses the threshold."""

import numpy as np
import pytest

from vla_jax.control import planner


def _run(config, heights, grasps, n_worlds=1):
    state = planner.initial_state(n_worlds)
    history = []
    for height, grasp in zip(heights, grasps):
        state, prompts = planner.update(config, state, height, grasp)
        history.append(prompts)
    return state, history


def test_switches_on_the_first_step_above_threshold_while_grasped():
    config = planner.PlannerConfig(lift_height=0.20)
    # hand descends from above the threshold (not grasped: must not switch), grasps, lifts.
    heights = [0.30, 0.22, 0.10, 0.05, 0.05, 0.12, 0.19, 0.20, 0.2001, 0.35, 0.10]
    grasps = [False, False, False, False, True, True, True, True, True, True, False]
    state, history = _run(config, heights, grasps)
    expected_switch = 8  # 0.2001 is the first height strictly above 0.20 with a grasp
    for step, prompts in enumerate(history):
        want = config.pass_prompt if step >= expected_switch else config.pick_prompt
        assert prompts == [want], step
    assert int(state.switch_step[0]) == expected_switch
    assert state.step == len(heights)


def test_height_without_grasp_never_switches_and_switch_is_one_way():
    config = planner.PlannerConfig(lift_height=0.20)
    _, history = _run(config, [0.5, 0.6, 0.7], [False] * 3)
    assert all(p == [planner.PICK_PROMPT] for p in history)
    # after switching, dropping below the threshold or losing the grasp keeps the pass prompt.
    _, history = _run(config, [0.3, 0.0, 0.0], [True, False, True])
    assert all(p == [planner.PASS_PROMPT] for p in history)


def test_batched_worlds_switch_independently():
    config = planner.PlannerConfig(lift_height=0.2)
    state = planner.initial_state(3)
    state, prompts = planner.update(config, state, np.array([0.3, 0.1, 0.3]), np.array([True, True, False]))
    assert prompts == [config.pass_prompt, config.pick_prompt, config.pick_prompt]
    state, prompts = planner.update(config, state, np.array([0.1, 0.25, 0.3]), np.array([True, True, False]))
    assert prompts == [config.pass_prompt, config.pass_prompt, config.pick_prompt]
    np.testing.assert_array_equal(state.switch_step, [0, 1, -1])


def test_prompts_default_to_the_task_strings_and_bad_config_is_rejected():
    assert planner.PlannerConfig().prompts == (
        "pick up the cube the person is pointing at",
        "pass the cube to the person",
    )
    with pytest.raises(ValueError, match="lift_height"):
        planner.PlannerConfig(lift_height=float("nan"))
    with pytest.raises(ValueError, match="ee_height"):
        planner.update(planner.PlannerConfig(), planner.initial_state(1), float("inf"), True)
