"""The environment API: every registered task resets and steps with finite values, the same seed
gives the same episode, the MJX and C MuJoCo engines agree on a short trajectory, and the
scripted teleoperator succeeds."""

import jax
import numpy as np
import pytest

from vla_jax.sim import tasks
from vla_jax.sim.env import make_env
from vla_jax.sim.teleop import Teleop



@pytest.mark.parametrize("task", sorted(tasks.TASKS))
def test_every_task_resets_and_steps_with_finite_state(task):
    env = make_env(task, "A", "mujoco")
    # Three worlds, as the teleoperator's test below: the same compiled programs.
    state = env.reset(jax.random.split(jax.random.key(0), 3))
    assert state.obs["proprio"].shape == (3, 23) and state.obs["keypoints"].shape == (3, 21, 3)
    hold = state.obs["proprio"]
    for _ in range(3):
        state = env.step(state, hold)
    for name in ("proprio", "qpos", "cube_pos", "keypoints", "palm_pos"):
        assert np.all(np.isfinite(np.asarray(state.obs[name]))), name
    assert all(np.all(np.isfinite(np.asarray(v))) for v in state.metrics.values())
    np.testing.assert_allclose(np.asarray(state.obs["time"]), 0.3, atol=1e-6)
    assert not np.any(np.asarray(state.success)) and np.all(np.asarray(state.failure) == tasks.NONE)
    if env.task.start_holding:  # the settled grasp holds the cube at the hand
        assert np.all(np.asarray(state.metrics["tcp_to_target"]) < 0.05)


def test_same_seed_same_episode_and_forced_target():
    env = make_env("pick", "A", "mujoco")
    teleop = Teleop(env)
    keys = jax.random.split(jax.random.key(7), 2)
    runs = []
    for _ in range(2):
        state = env.reset(keys, target=np.array([1, 0]))
        params = teleop.init(keys, state)
        for _ in range(25):
            state = env.step(state, teleop(params, state))
        runs.append(state)
    np.testing.assert_array_equal(np.asarray(runs[0].obs["qpos"]), np.asarray(runs[1].obs["qpos"]))
    np.testing.assert_array_equal(np.asarray(runs[0].obs["target"]), [1, 0])
    other = env.reset(jax.random.split(jax.random.key(8), 2))
    assert not np.allclose(np.asarray(other.obs["cube_pos"]), np.asarray(env.reset(keys).obs["cube_pos"]))


@pytest.mark.slow  # MJX's step compiles for ~3 min on 2 cores (the bare engine as much as the env)
def test_mjx_and_c_mujoco_agree_on_a_short_trajectory():
    c_env, mjx_env = make_env("pick", "A", "mujoco"), make_env("pick", "A", "mjx")
    keys = jax.random.split(jax.random.key(1), 1)
    c_state, mjx_state = c_env.reset(keys), mjx_env.reset(keys)
    np.testing.assert_allclose(np.asarray(mjx_state.obs["qpos"]), np.asarray(c_state.obs["qpos"]), atol=1e-6)
    teleop = Teleop(c_env)
    params = teleop.init(keys, c_state)
    # Start the teleoperator's motion at once, so the arm moves during the compared steps.
    params = dict(params, gesture_seen=params["gesture_seen"] * 0.0, reaction=params["reaction"] * 0.0)
    for _ in range(4):
        action = teleop(params, c_state)
        c_state, mjx_state = c_env.step(c_state, action), mjx_env.step(mjx_state, action)
    moved = np.abs(np.asarray(c_state.obs["qpos"][0, :7]) - np.asarray(c_env.reset(keys).obs["qpos"][0, :7])).max()
    assert moved > 0.02  # the arm really moved
    np.testing.assert_allclose(np.asarray(mjx_state.obs["qpos"]), np.asarray(c_state.obs["qpos"]), atol=2e-3)
    np.testing.assert_allclose(np.asarray(mjx_state.obs["proprio"]), np.asarray(c_state.obs["proprio"]), atol=2e-3)


@pytest.mark.parametrize(
    "task",
    # pick_then_pass is a 15 s episode with its own compile: a few minutes on 2 cores.
    ["pick", "pass", pytest.param("pick_then_pass", marks=pytest.mark.slow)],
)
def test_teleop_succeeds_on_a_handful_of_seeds(task):
    env = make_env(task, "A", "mujoco")
    teleop = Teleop(env)
    keys = jax.random.split(jax.random.key(11), 3)
    state = env.reset(keys)
    params = teleop.init(keys, state)
    for _ in range(int(round(env.task.episode_s / env.control_dt))):
        state = env.step(state, teleop(params, state))
    assert np.all(np.asarray(state.success)), np.asarray(state.failure)
    if task != "pass":  # the indicated cube, not the other, went up
        assert np.all(np.asarray(state.info["target_lifted"])) and not np.any(np.asarray(state.info["other_lifted"]))
