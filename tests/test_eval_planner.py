"""The evaluation's planner signals on a hand-made pick trajectory: the prompt switches exactly on
the first control step where the tool centre holding a cube is above the threshold."""

import numpy as np

from vla_jax.control import planner
from vla_jax.eval.rollout import planner_inputs


def _trajectory():
    """Tool heights and cube positions of one world: start high (no cube), descend, grasp, lift."""
    heights = [0.30, 0.26, 0.15, 0.06, 0.03, 0.03, 0.10, 0.18, 0.2499, 0.2501, 0.30, 0.10]
    cube_on_table = np.array([0.5, 0.1, 0.025])
    other_cube = np.array([0.5, -0.1, 0.025])
    tools, cubes = [], []
    for step, z in enumerate(heights):
        tool = np.array([0.5, 0.1, z])
        held = 5 <= step <= 10  # grasped from step 5, dropped again at step 11
        cube = tool + np.array([0.0, 0.005, 0.0]) if held else cube_on_table
        tools.append(tool)
        cubes.append(np.stack([cube, other_cube]))
    return heights, tools, cubes


def test_switches_on_the_first_grasped_step_above_threshold():
    config = planner.PlannerConfig(lift_height=0.25)
    state = planner.initial_state(1)
    heights, tools, cubes = _trajectory()
    history = []
    for tool, cube in zip(tools, cubes):
        proprio = np.zeros((1, 23))
        proprio[0, :3] = tool
        height, grasped = planner_inputs(proprio, cube[None], grasp_distance=0.03)
        assert height[0] == tool[2]
        state, prompts = planner.update(config, state, height, grasped)
        history.append(prompts[0])
    # step 0 is above the threshold without a cube, steps 4-8 hold a cube below it, 0.2501 at
    # step 9 is the first grasped height above 0.25; the switch is one-way (step 11 drops it).
    expected = [config.pick_prompt] * 9 + [config.pass_prompt] * 3
    assert history == expected
    assert int(state.switch_step[0]) == 9


def test_grasp_signal_is_the_nearest_cube_within_the_distance():
    proprio = np.zeros((3, 23))
    proprio[:, :3] = [[0.0, 0.0, 0.2], [0.0, 0.0, 0.2], [0.0, 0.0, 0.2]]
    cubes = np.array([
        [[0.0, 0.0, 0.21], [1.0, 0.0, 0.0]],  # first cube 1 cm away
        [[1.0, 0.0, 0.0], [0.0, 0.029, 0.2]],  # second cube 2.9 cm away
        [[0.0, 0.031, 0.2], [1.0, 0.0, 0.0]],  # 3.1 cm: not held
    ])
    height, grasped = planner_inputs(proprio, cubes, grasp_distance=0.03)
    np.testing.assert_array_equal(grasped, [True, True, False])
    np.testing.assert_allclose(height, 0.2)
