"""Two physics engines behind one small interface, so the environment code is written once.

Both take the same inputs per world and policy step: actuator targets ``ctrl [W, 23]`` and the
collaborator's mocap pose ``mocap_pos [W, M, 3]``, ``mocap_quat [W, M, 4]``, held for ``nstep``
physics steps. Nothing Python runs per physics step.

- ``MjxEngine``: the physics state is an ``mjx.Data`` per world; ``advance`` is a ``lax.fori_loop``
  of ``mjx.step`` that the environment jits and vmaps. The MJX model is closed over, never passed
  as a jitted argument (that was ~1 step/s here).
- ``MujocoEngine``: the physics state is MuJoCo's full physics state vector (``mjSTATE_FULLPHYSICS``,
  float64) per world; ``advance`` is ``mujoco.rollout`` over the batch on a native thread pool.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
_CONTROL = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT


class MjxEngine:
    """Per-world pure functions on ``mjx.Data`` (vmap them)."""

    name = "mjx"
    batched_in_python = False

    def __init__(self, model: mujoco.MjModel):
        from mujoco import mjx  # imported here: it prints warp import notices on load

        self._mjx = mjx
        self.model = model
        self.mjx_model = mjx.put_model(model)
        self._template = mjx.make_data(model)

    def init(self, qpos, ctrl, mocap_pos, mocap_quat):
        data = self._template.replace(qpos=qpos, ctrl=ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        return self._mjx.forward(self.mjx_model, data)

    def advance(self, data, ctrl, mocap_pos, mocap_quat, nstep: int):
        data = data.replace(ctrl=ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        mx = self.mjx_model
        return jax.lax.fori_loop(0, nstep, lambda _, d: self._mjx.step(mx, d), data)

    def zero_time(self, data):
        return data.replace(time=jnp.zeros_like(data.time))

    def qpos(self, data):
        return data.qpos

    def qvel(self, data):
        return data.qvel

    def time(self, data):
        return data.time


class MujocoEngine:
    """Batched C MuJoCo on the CPU: numpy in, numpy out; the state is a flat float64 vector."""

    name = "mujoco"
    batched_in_python = True

    def __init__(self, model: mujoco.MjModel, threads: int | None = None):
        self.model = model
        threads = threads or os.cpu_count() or 1
        self._datas = [mujoco.MjData(model) for _ in range(threads)]
        self.nstate = mujoco.mj_stateSize(model, _STATE)
        # Slices of the full physics state [time, qpos, qvel, act, ...]; mocap is an input, not in it.
        self._qpos = self._slice(mujoco.mjtState.mjSTATE_QPOS)
        self._qvel = self._slice(mujoco.mjtState.mjSTATE_QVEL)
        self._time = self._slice(mujoco.mjtState.mjSTATE_TIME)

    def _slice(self, component) -> slice:
        start = 0
        for bit in range(mujoco.mjtState.mjNSTATE.value):
            flag = 1 << bit
            if not (_STATE & flag):
                continue
            size = mujoco.mj_stateSize(self.model, flag)
            if flag == component:
                return slice(start, start + size)
            start += size
        raise ValueError(f"state component {component} not in the full physics state")

    def init(self, qpos, ctrl, mocap_pos, mocap_quat):
        """Full physics states [W, nstate] with the given configuration at rest, time 0."""
        qpos, ctrl = np.asarray(qpos, np.float64), np.asarray(ctrl, np.float64)
        mocap_pos, mocap_quat = np.asarray(mocap_pos, np.float64), np.asarray(mocap_quat, np.float64)
        data = self._datas[0]
        states = np.zeros((qpos.shape[0], self.nstate))
        for w in range(qpos.shape[0]):
            mujoco.mj_resetData(self.model, data)
            data.qpos[:], data.ctrl[:] = qpos[w], ctrl[w]
            data.mocap_pos[:], data.mocap_quat[:] = mocap_pos[w], mocap_quat[w]
            mujoco.mj_forward(self.model, data)
            mujoco.mj_getState(self.model, data, states[w], _STATE)
        return states

    def advance(self, states, ctrl, mocap_pos, mocap_quat, nstep: int):
        """States [W, nstate] after nstep physics steps with constant inputs."""
        from mujoco import rollout

        batch = states.shape[0]
        control = np.concatenate(
            [np.asarray(ctrl, np.float64), np.asarray(mocap_pos, np.float64).reshape(batch, -1), np.asarray(mocap_quat, np.float64).reshape(batch, -1)],
            axis=1,
        )[:, None, :]  # a singleton time axis: rollout holds the inputs for all nstep steps
        out, _ = rollout.rollout(self.model, self._datas, np.asarray(states), control, control_spec=_CONTROL, nstep=nstep)
        return out[:, -1]

    def zero_time(self, states):
        states = np.array(states)
        states[:, self._time] = 0.0
        return states

    def qpos(self, states):
        return states[..., self._qpos]

    def qvel(self, states):
        return states[..., self._qvel]

    def time(self, states):
        return states[..., self._time][..., 0]


def make_engine(name: str, model: mujoco.MjModel, threads: int | None = None):
    """``threads``: the C engine's rollout thread pool (default: all cores); MJX ignores it."""
    if name == "mjx":
        return MjxEngine(model)
    if name == "mujoco":
        return MujocoEngine(model, threads)
    raise ValueError(f"engine: unknown engine {name!r}; expected 'mjx' or 'mujoco'")
