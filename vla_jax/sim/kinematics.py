"""Panda arm kinematics in pure JAX: forward kinematics from the public DH table, and DLS IK.

The same function drives both engines (MJX and C MuJoCo), so the controller is one piece of code:
the commanded tool pose is turned into arm joint targets at the policy rate, and position
actuators track those targets at the simulation rate.

Franka Emika's published parameters use the *modified* (Craig) DH convention:
``T_{i-1,i} = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(q_i) TransZ(d_i)``. The MJCF builder places each
link body from the same table (``body_offset``), so this FK and MuJoCo agree to float precision.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.rotation import quat_to_matrix

# (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7, then the flange (fixed, q = 0).
PANDA_DH = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
        [0.0, 0.107, 0.0],
    ]
)
PANDA_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# Franka's "ready" posture: tool pointing down, elbow up; the IK's null-space rest posture.
PANDA_READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
# The hand is mounted on the flange turned by -45 degrees about the flange z axis (as Franka's
# own gripper is), so that at the ready posture the fingers point along world +x.
HAND_MOUNT_YAW = -np.pi / 4
# Tool centre point in the hand-mount frame: the centre of a grasped cube (see hand.py).
TCP_OFFSET = np.array([0.0, 0.0, 0.095])


def body_offset(a: float, d: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and (w, x, y, z) quaternion of link i in link i-1 (joint about the new z)."""
    pos = np.array([a, -np.sin(alpha) * d, np.cos(alpha) * d])
    quat = np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])
    return pos, quat


def _rot_x(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tool_pose(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World position [3] and rotation matrix [3, 3] of the tool centre point for arm joints q [7]."""
    rot = jnp.eye(3)
    pos = jnp.zeros(3)
    for i in range(8):
        a, d, alpha = PANDA_DH[i]
        joint = q[i] if i < 7 else 0.0
        rot_link = _rot_x(alpha) @ _rot_z(joint)
        pos = pos + rot @ (jnp.array([a, 0.0, 0.0]) + _rot_x(alpha) @ jnp.array([0.0, 0.0, d]))
        rot = rot @ rot_link
    rot = rot @ _rot_z(HAND_MOUNT_YAW)
    return pos + rot @ jnp.asarray(TCP_OFFSET), rot



def mat_to_quat(rot: jax.Array) -> jax.Array:
    """(w, x, y, z) quaternion with w >= 0 of a rotation matrix (Shepperd's branch-free form)."""
    trace = jnp.trace(rot)
    candidates = jnp.array(
        [
            [1 + trace, rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]],
            [rot[2, 1] - rot[1, 2], 1 + 2 * rot[0, 0] - trace, rot[0, 1] + rot[1, 0], rot[0, 2] + rot[2, 0]],
            [rot[0, 2] - rot[2, 0], rot[0, 1] + rot[1, 0], 1 + 2 * rot[1, 1] - trace, rot[1, 2] + rot[2, 1]],
            [rot[1, 0] - rot[0, 1], rot[0, 2] + rot[2, 0], rot[1, 2] + rot[2, 1], 1 + 2 * rot[2, 2] - trace],
        ]
    )
    best = jnp.argmax(jnp.array([trace, rot[0, 0], rot[1, 1], rot[2, 2]]))
    quat = candidates[best]
    quat = quat / jnp.linalg.norm(quat)
    return quat * jnp.where(quat[0] < 0, -1.0, 1.0)


def _pose_error(q, target_pos, target_rot):
    pos, rot = tool_pose(q)
    # Orientation error as the vee of the skew part of R_target R^T: first order in the angle,
    # and smooth, which is what damped least squares needs.
    err_rot = target_rot @ rot.T
    rot_err = 0.5 * jnp.array(
        [err_rot[2, 1] - err_rot[1, 2], err_rot[0, 2] - err_rot[2, 0], err_rot[1, 0] - err_rot[0, 1]]
    )
    return jnp.concatenate([target_pos - pos, rot_err])


def solve_ik(
    q_start: jax.Array,
    target_pos: jax.Array,
    target_quat: jax.Array,
    iterations: int = 12,
    damping: float = 0.03,
    posture_gain: float = 0.05,
) -> jax.Array:
    """Arm joint targets [7] whose tool pose reaches (target_pos [3], target_quat [4] wxyz).

    Damped least squares from ``q_start`` with a null-space pull toward the ready posture, clamped
    to the joint limits after every iteration. Fixed iteration count, so it jits and vmaps.
    """
    target_rot = quat_to_matrix(target_quat)
    lower, upper = jnp.asarray(PANDA_LOWER), jnp.asarray(PANDA_UPPER)

    def iteration(_, q):
        err = _pose_error(q, target_pos, target_rot)
        jac = -jax.jacfwd(_pose_error)(q, target_pos, target_rot)
        jjt = jac @ jac.T + damping**2 * jnp.eye(6)
        dq = jac.T @ jnp.linalg.solve(jjt, err)
        null = jnp.eye(7) - jac.T @ jnp.linalg.solve(jjt, jac)
        dq = dq + posture_gain * null @ (jnp.asarray(PANDA_READY) - q)
        return jnp.clip(q + dq, lower, upper)

    return jax.lax.fori_loop(0, iterations, iteration, q_start)
