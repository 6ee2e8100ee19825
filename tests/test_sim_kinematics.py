"""Arm kinematics: the DH forward kinematics equals MuJoCo's placement of the generated MJCF, the
quaternion conversions are inverse to each other, and IK reaches poses that FK produced."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vla_jax.actions.rotation import quat_to_matrix
from vla_jax.sim import kinematics, scene


@pytest.fixture(scope="module")
def model():
    return scene.build_model("A")


def test_dh_forward_kinematics_matches_mujoco_tcp_site(model):
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(kinematics.PANDA_LOWER, kinematics.PANDA_UPPER)
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        pos, rot = kinematics.tool_pose(jnp.asarray(q))
        np.testing.assert_allclose(pos, data.site("tcp").xpos, atol=1e-5)
        np.testing.assert_allclose(rot, data.site("tcp").xmat.reshape(3, 3), atol=1e-5)


def test_ready_posture_points_the_hand_down_with_fingers_forward():
    _, rot = kinematics.tool_pose(jnp.asarray(kinematics.PANDA_READY))
    # tool z = world -z (approach down), tool x = world +x (fingers forward): Rx(pi)
    np.testing.assert_allclose(rot, np.diag([1.0, -1.0, -1.0]), atol=2e-3)


def test_quaternion_matrix_round_trip_and_known_value():
    np.testing.assert_allclose(quat_to_matrix(jnp.array([0.0, 1.0, 0.0, 0.0])), np.diag([1.0, -1.0, -1.0]), atol=1e-6)
    quats = jax.random.normal(jax.random.key(0), (20, 4))
    quats = quats / jnp.linalg.norm(quats, axis=1, keepdims=True)
    quats = quats * jnp.sign(quats[:, :1])
    back = jax.vmap(kinematics.mat_to_quat)(jax.vmap(quat_to_matrix)(quats))
    np.testing.assert_allclose(back, quats, atol=1e-5)


def test_ik_reaches_poses_produced_by_forward_kinematics():
    ik = jax.jit(jax.vmap(lambda q0, p, quat: kinematics.solve_ik(q0, p, quat, iterations=40)))
    rng = np.random.default_rng(1)
    # Targets near the ready posture's workspace (where the teleoperator works).
    q_true = kinematics.PANDA_READY + rng.uniform(-0.4, 0.4, (8, 7))
    q_true = np.clip(q_true, kinematics.PANDA_LOWER, kinematics.PANDA_UPPER)
    pos, rot = jax.vmap(kinematics.tool_pose)(jnp.asarray(q_true))
    quat = jax.vmap(kinematics.mat_to_quat)(rot)
    q = ik(jnp.tile(jnp.asarray(kinematics.PANDA_READY), (8, 1)), pos, quat)
    reached, reached_rot = jax.vmap(kinematics.tool_pose)(q)
    np.testing.assert_allclose(reached, pos, atol=2e-3)
    np.testing.assert_allclose(reached_rot, rot, atol=1e-2)
    assert np.all(q >= kinematics.PANDA_LOWER - 1e-6) and np.all(q <= kinematics.PANDA_UPPER + 1e-6)
