"""The environment: pure ``reset(rng) -> State`` and ``step(state, action) -> State`` at the policy
rate, batched over worlds, on either engine.

``action`` is the raw 23-D command ``[pos(3), quat(4, wxyz), hand_joints(16)]`` of the tool centre
point in the world (= robot base) frame. Each step runs the one controller: damped-least-squares
IK from the commanded pose to arm joint targets (``kinematics.solve_ik``), the 16 hand commands
clipped to the joint limits, then ``nstep`` physics steps in which position actuators track the
targets and the collaborator's mocap hand holds its pose at the end of the step.

Every method takes and returns *batched* values (leading axis W worlds; one world is W = 1):
``rng`` is a key array [W]. On MJX the whole step is one jitted, vmapped function; on C MuJoCo the
controller and the task logic are jitted JAX and the physics is ``mujoco.rollout`` on threads.

State.obs holds: ``proprio [23]`` (measured tool pose and hand joints, the raw state layout),
``qpos [37]``, ``cube_pos [2, 3]``, ``cube_quat [2, 4]``, ``keypoints [21, 3]`` (world, metres),
``palm_pos [3]`` (collaborator palm centre), ``phase []`` (which prompt of the task is current),
``time []``, ``target []`` (the indicated cube: privileged, for the scripted teleoperator and
labels). State.failure is an index into ``tasks.FAILURES``.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.sim import collaborator, hand, kinematics, scene, tasks
from vla_jax.sim.engines import make_engine

POLICY_HZ = 10.0
HOLD_TCP = np.array([0.42, 0.0, 0.22])  # where tasks that start holding a cube start
DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # tool z pointing down, fingers along world +x
_SETTLE_S = 0.4


@flax.struct.dataclass
class State:
    physics: Any  # mjx.Data (MJX) or float64 [nstate] full physics state (C MuJoCo)
    obs: dict
    success: jax.Array  # bool, latched
    failure: jax.Array  # int32 index into tasks.FAILURES
    done: jax.Array  # bool
    metrics: dict
    info: dict


def yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


class Env:
    """One task with one collaborator identity on one engine ("mujoco" or "mjx")."""

    def __init__(
        self, task: str = "pick", collaborator_name: str = "A", engine: str = "mujoco", control_hz: float = POLICY_HZ,
        threads: int | None = None,
    ):
        self.task = tasks.get_task(task)
        self.identity = collaborator.get_identity(collaborator_name)
        self.model = scene.build_model(collaborator_name)
        self.engine = make_engine(engine, self.model, threads)
        self.control_dt = 1.0 / control_hz
        self.nstep = int(round(self.control_dt / scene.TIMESTEP))
        if abs(self.nstep * scene.TIMESTEP - self.control_dt) > 1e-9:
            raise ValueError(f"control_hz: {control_hz} is not a divisor of the {1 / scene.TIMESTEP:.0f} Hz simulation rate")
        self._palm_half = collaborator.PALM_BOX_HALF * self.identity.hand_scale
        self._mocap_at_jit = jax.jit(self._mocap_at)
        if self.engine.batched_in_python:
            self._initial = jax.jit(jax.vmap(self._initial_world))
            self._pre = jax.jit(jax.vmap(self._pre_world))
            self._post = jax.jit(jax.vmap(self._post_world))
        else:
            self._reset_mjx = jax.jit(jax.vmap(self._reset_world_mjx))
            self._step_mjx = jax.jit(jax.vmap(self._step_world_mjx))

    # ----- the public, batched API -------------------------------------------------------------
    def reset(self, rng: jax.Array, target: jax.Array | None = None) -> State:
        """States [W] from keys [W]; ``target`` [W] forces the indicated cube (-1: random)."""
        target = jnp.full(rng.shape[:1], -1, jnp.int32) if target is None else jnp.asarray(target, jnp.int32)
        if not self.engine.batched_in_python:
            return self._reset_mjx(rng, target)
        qpos, ctrl, info = self._initial(rng, target)
        mocap_pos, mocap_quat = self._mocap_at_jit(info, jnp.zeros(rng.shape[:1]))
        physics = self.engine.init(qpos, ctrl, mocap_pos, mocap_quat)
        if self.task.start_holding:
            physics = self.engine.zero_time(self.engine.advance(physics, ctrl, mocap_pos, mocap_quat, round(_SETTLE_S / scene.TIMESTEP)))
        return self._observe(physics, info)

    def step(self, state: State, action: jax.Array) -> State:
        """States [W] one policy step later, for raw actions [W, 23]."""
        if not self.engine.batched_in_python:
            return self._step_mjx(state, action)
        ctrl, mocap_pos, mocap_quat = self._pre(state.obs, state.info, action)
        physics = self.engine.advance(state.physics, ctrl, mocap_pos, mocap_quat, self.nstep)
        return self._observe(physics, state.info)

    def scene_pose(self, state: State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """qpos [W, 37], mocap_pos [W, M, 3], mocap_quat [W, M, 4] of States [W] (for rendering)."""
        pos, quat = self._mocap_at_jit(state.info, state.obs["time"])
        return np.asarray(state.obs["qpos"]), np.asarray(pos), np.asarray(quat)

    # ----- engine glue -------------------------------------------------------------------------
    def _mocap_at(self, info, time):
        pos, quat, _ = jax.vmap(self._collaborator_world)(info, time)
        return pos, quat

    def _observe(self, physics, info) -> State:
        engine = self.engine
        fields = self._post(info, jnp.asarray(engine.qpos(physics)), jnp.asarray(engine.qvel(physics)), jnp.asarray(engine.time(physics)))
        return State(physics=physics, **fields)

    def _reset_world_mjx(self, rng, target):
        qpos, ctrl, info = self._initial_world(rng, target)
        pos, quat, _ = self._collaborator_world(info, jnp.zeros(()))
        data = self.engine.init(qpos, ctrl, pos, quat)
        if self.task.start_holding:
            data = self.engine.zero_time(self.engine.advance(data, ctrl, pos, quat, round(_SETTLE_S / scene.TIMESTEP)))
        return State(physics=data, **self._post_world(info, data.qpos, data.qvel, data.time))

    def _step_world_mjx(self, state, action):
        ctrl, pos, quat = self._pre_world(state.obs, state.info, action)
        data = self.engine.advance(state.physics, ctrl, pos, quat, self.nstep)
        return State(physics=data, **self._post_world(state.info, data.qpos, data.qvel, data.time))

    # ----- per-world pure JAX pieces (shared by both engines) ------------------------------------
    def _initial_world(self, rng, target):
        """Randomised initial qpos [37], actuator targets [23] and the episode info."""
        k_target, k_side, k_x, k_y, k_yaw, k_palm, k_script = jax.random.split(rng, 7)
        target = jnp.where(target < 0, jax.random.bernoulli(k_target).astype(jnp.int32), target)
        # One cube on each side of the centre line, which one is random.
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        xs = jax.random.uniform(k_x, (2,), minval=0.44, maxval=0.56)
        ys = jax.random.uniform(k_y, (2,), minval=0.07, maxval=0.16) * jnp.array([side, -side])
        yaws = jax.random.uniform(k_yaw, (2,), minval=-0.5, maxval=0.5)
        cube_pos = jnp.stack([xs, ys, jnp.full(2, scene.CUBE_HALF)], -1)
        cube_quat = yaw_quat(yaws)
        palm_xy = jnp.array(
            [jax.random.uniform(k_palm, (), minval=self.task.palm_x[0], maxval=self.task.palm_x[1]),
             jax.random.uniform(jax.random.fold_in(k_palm, 1), (), minval=self.task.palm_y[0], maxval=self.task.palm_y[1])]
        )
        arm = jnp.asarray(kinematics.PANDA_READY)
        hand_q = jnp.asarray(hand.OPEN)
        hand_ctrl = hand_q
        if self.task.start_holding:
            arm = kinematics.solve_ik(arm, jnp.asarray(HOLD_TCP), jnp.asarray(DOWN), iterations=30)
            tcp_pos, tcp_rot = kinematics.tool_pose(arm)
            held = jnp.concatenate([tcp_pos, kinematics.mat_to_quat(tcp_rot)])
            hand_q = jnp.asarray(hand.GRASP_CONTACT)
            hand_ctrl = hand.posture(jnp.array([1.0, 0.0, 0.0]))
            cube_pos = jnp.where((jnp.arange(2) == target)[:, None], held[:3], cube_pos)
            cube_quat = jnp.where((jnp.arange(2) == target)[:, None], held[3:], cube_quat)
        qpos = jnp.concatenate([arm, hand_q, cube_pos[0], cube_quat[0], cube_pos[1], cube_quat[1]])
        target_pos = jnp.where(target == 0, cube_pos[0], cube_pos[1])
        script = collaborator.sample_script(self.identity, k_script, target_pos, palm_xy)
        info = {
            "rng": rng,
            "target": target,
            "script": script,
            "switch_time": jnp.asarray(jnp.inf),
            "target_lifted": jnp.asarray(False),
            "other_lifted": jnp.asarray(False),
            "success": jnp.asarray(False),
        }
        return qpos, jnp.concatenate([arm, hand_ctrl]), info

    def _collaborator_world(self, info, time):
        pose = collaborator.hand_pose(self.identity, info["script"], self.task.gesture, time, info["switch_time"])
        return collaborator.mocap_targets(self.identity, pose)

    def _pre_world(self, obs, info, action):
        """Actuator targets [23] and the collaborator mocap for the next nstep physics steps."""
        arm = kinematics.solve_ik(obs["qpos"][scene.ARM_QPOS], action[:3], action[3:7])
        hand_ctrl = jnp.clip(action[7:], hand.JOINT_LOWER, hand.JOINT_UPPER)
        pos, quat, _ = self._collaborator_world(info, obs["time"] + self.control_dt)
        return jnp.concatenate([arm, hand_ctrl]), pos, quat

    def _post_world(self, info, qpos, qvel, time):
        """Observations, task evaluation and metrics at a physics state."""
        tcp_pos, tcp_rot = kinematics.tool_pose(qpos[scene.ARM_QPOS])
        cube_pos = jnp.stack([qpos[s][:3] for s in scene.CUBE_QPOS])
        cube_quat = jnp.stack([qpos[s][3:] for s in scene.CUBE_QPOS])
        _, _, keypoints = self._collaborator_world(info, time)
        wrist, rot, _ = collaborator.hand_pose(self.identity, info["script"], self.task.gesture, time, info["switch_time"])
        palm_pos = wrist + rot @ (jnp.array([0.05, 0.0, -0.012]) * self.identity.hand_scale)
        success, failure, phase, info = tasks.evaluate(self.task, info, cube_pos, tcp_pos, (palm_pos, rot, self._palm_half), time)
        target_pos = jnp.where(info["target"] == 0, cube_pos[0], cube_pos[1])
        other_pos = jnp.where(info["target"] == 0, cube_pos[1], cube_pos[0])
        obs = {
            "proprio": jnp.concatenate([tcp_pos, kinematics.mat_to_quat(tcp_rot), qpos[scene.HAND_QPOS]]),
            "qpos": qpos,
            "cube_pos": cube_pos,
            "cube_quat": cube_quat,
            "keypoints": keypoints,
            "palm_pos": palm_pos,
            "phase": phase,
            "time": time,
            "target": info["target"],
        }
        metrics = {
            "target_height": target_pos[2] - scene.CUBE_HALF,
            "other_height": other_pos[2] - scene.CUBE_HALF,
            "tcp_to_target": jnp.linalg.norm(tcp_pos - target_pos),
            "target_to_palm": jnp.linalg.norm(target_pos - palm_pos),
            "max_speed": jnp.max(jnp.abs(qvel)),
        }
        done = success | (failure != tasks.NONE)
        return {"obs": obs, "success": success, "failure": failure, "done": done, "metrics": metrics, "info": info}


@functools.lru_cache(maxsize=None)
def make_env(
    task: str = "pick", collaborator_name: str = "A", engine: str = "mujoco", control_hz: float = POLICY_HZ,
    threads: int | None = None,
) -> Env:
    """A cached environment (building and compiling one is seconds, more on MJX)."""
    return Env(task, collaborator_name, engine, control_hz, threads)
