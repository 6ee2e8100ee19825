"""The scripted teleoperator's wrist yaw: a first-order approach to the cube's yaw, so the rest of
the turn follows from the last two frames; the commanded quaternion follows that profile, stops
turning when the fingers start to close, and the turn is all but done at the earliest grasp."""

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.rotation import quat_angle_between, quat_mul
from vla_jax.sim import teleop
from vla_jax.sim.env import DOWN, make_env, yaw_quat

TAU = teleop.YAW_TIME_CONSTANT_S


def test_yaw_weight_is_zero_before_the_start_and_solves_the_first_order_equation():
    np.testing.assert_array_equal(np.asarray(teleop.yaw_weight(jnp.array([-1.0, -0.01, 0.0]))), 0.0)
    elapsed = jnp.linspace(0.05, 3.0, 12)
    rate = jax.vmap(jax.grad(teleop.yaw_weight))(elapsed)
    # dw/dt = (1 - w) / tau, and w -> 1.
    np.testing.assert_allclose(np.asarray(rate), np.asarray((1 - teleop.yaw_weight(elapsed)) / TAU),
                               rtol=1e-5, atol=1e-6)  # float32: 1 - w loses digits as w -> 1
    assert float(teleop.yaw_weight(jnp.array(20 * TAU))) > 1 - 1e-8


def test_the_rest_of_the_turn_is_linear_in_the_last_step():
    """For t >= dt: w(t + k dt) - w(t) = (w(t) - w(t - dt)) (1 - exp(-k dt / tau)) / (exp(dt / tau) - 1),
    one set of coefficients for every episode: what makes recorded rotation chunks predictable."""
    dt, k = 0.1, np.arange(1, 17)
    for t in (0.1, 0.35, 0.8, 1.7):
        last_step = float(teleop.yaw_weight(t) - teleop.yaw_weight(t - dt))
        future = np.asarray(teleop.yaw_weight(t + k * dt) - teleop.yaw_weight(t))
        predicted = last_step * (1 - np.exp(-k * dt / TAU)) / (np.exp(dt / TAU) - 1)
        np.testing.assert_allclose(future, predicted, rtol=1e-4, atol=1e-7)


def test_commanded_wrist_follows_the_profile_stops_at_the_grasp_and_is_aligned_by_then():
    env = make_env("pick", "A", "mujoco")
    keys = jax.random.split(jax.random.key(3), 1)
    state = env.reset(keys)
    params = jax.tree.map(lambda x: x[0], teleop.Teleop(env).init(keys, state))
    obs, info = jax.tree.map(lambda x: x[0], (state.obs, state.info))
    t_start = params["gesture_seen"] + params["reaction"]
    yaw = params["grasp_yaw"]
    close = (1.3 + 0.8) / params["speed"]  # reach + descent: the fingers start to close
    for elapsed in (-0.3, 0.0, 0.2, 0.6, 1.5, close + 0.3, close + 2.0):
        action = teleop.act(env, params, {**obs, "time": t_start + elapsed}, info)
        expected = quat_mul(yaw_quat(yaw * teleop.yaw_weight(jnp.minimum(elapsed, close))), jnp.asarray(DOWN))
        assert float(quat_angle_between(action[3:7], expected)) < 1e-5, elapsed
    # The earliest grasp closes (1.3 + 0.8) / 1.2 s after the start (speed <= 1.2): the wrist is
    # within exp(-3.5) of the turn (under 1 deg for the cubes' |yaw| <= 0.5 rad) by then.
    earliest_grasp = (1.3 + 0.8) / 1.2
    assert 1 - float(teleop.yaw_weight(earliest_grasp)) < np.exp(-3.5) + 1e-6
    action = teleop.act(env, params, {**obs, "time": t_start + earliest_grasp}, info)
    aligned = quat_mul(yaw_quat(yaw), jnp.asarray(DOWN))
    assert float(quat_angle_between(action[3:7], aligned)) <= np.exp(-3.5) * abs(float(yaw)) + 1e-5
