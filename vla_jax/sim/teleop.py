"""The scripted teleoperator: the expert that drives the simulated rig as the paper's glove
operator drove the real one.

It reads the true target (the simulator's ground truth), waits until the collaborator's gesture
is visible plus a reaction time, reaches above the indicated cube, descends, closes the hand with
the grasp synergy, always lifts (the planner's cue), and for passing carries the cube over the
offered palm, lowers it, opens the hand and withdraws. Timing, paths and grasp offsets vary per
episode; the hand command is a few synergy weights (hand.SYNERGIES) that drift smoothly plus
small per-joint noise, the structure glove data has, so a PCA of the hand joints is dominated by a
few components.

Pure JAX and deterministic per key: ``params = init(rng, state)`` once per episode (it reads the
initial state), then ``action = act(params, state)`` at any rate. Both are per-world; ``Teleop``
wraps them as a batched policy on the env's State.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.rotation import quat_mul, rotvec_to_quat
from vla_jax.sim import collaborator, hand, kinematics, scene
from vla_jax.sim.env import DOWN, Env, yaw_quat

LIFT_Z = 0.26  # tool height after lifting
# The wrist turns to the cube's yaw as a first-order approach that starts with the reach,
# yaw(t) = grasp_yaw * (1 - exp(-(t - t0) / tau)). Its rate is the turn still to go over tau, so a
# policy can read the rest of the turn off its last two proprio frames (the remainder of a
# smoothstep turn also depends on the turn's unobservable phase). One tau for every episode keeps
# that ratio fixed; 0.5 s leaves exp(-3.5) = 3 % of the turn (under 1 deg) at the earliest grasp,
# 2.1 s / 1.2 after the start, where the wrist stops turning (`_pick_plan`).
YAW_TIME_CONSTANT_S = 0.5
READY_TCP = np.asarray(kinematics.tool_pose(jnp.asarray(kinematics.PANDA_READY))[0])
# Nominal synergy weights (grasp, opposition, spread) per phase.
_OPEN_W = np.array([0.0, 0.0, 0.0])
_PRESHAPE_W = np.array([0.1, 0.5, 0.4])
_GRASP_W = np.array([1.0, 0.15, 0.0])
_RELEASE_W = np.array([-0.1, 0.1, 0.0])


def _smooth(s):
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def yaw_weight(elapsed):
    """The fraction of the wrist's yaw turn done ``elapsed`` seconds after it starts (0 before)."""
    return 1.0 - jnp.exp(-jnp.maximum(elapsed, 0.0) / YAW_TIME_CONSTANT_S)


def _segment(a, b, s, arc):
    """A point on the way from a to b (s in [0, 1]) with a sideways/upward arc."""
    w = _smooth(s)
    return a + w * (b - a) + arc * jnp.sin(np.pi * jnp.clip(s, 0.0, 1.0))


def init(env: Env, rng: jax.Array, state_obs: dict, state_info: dict) -> dict:
    """Per-episode teleoperator randomness and the plan's fixed points (one world)."""
    keys = jax.random.split(rng, 8)
    target = state_info["target"]
    cube = jnp.where(target == 0, state_obs["cube_pos"][0], state_obs["cube_pos"][1])
    quat = jnp.where(target == 0, state_obs["cube_quat"][0], state_obs["cube_quat"][1])
    yaw = 2 * jnp.arctan2(quat[3], quat[0])
    yaw = jnp.mod(yaw + np.pi / 4, np.pi / 2) - np.pi / 4  # a cube's yaw is defined modulo 90 deg
    uniform = lambda k, shape, lo, hi: jax.random.uniform(k, shape, minval=lo, maxval=hi)
    return {
        "rng": keys[0],
        "speed": uniform(keys[1], (), 0.85, 1.2),
        "reaction": uniform(keys[2], (), 0.25, 0.6),
        "grasp_pos": cube + uniform(keys[3], (3,), -1.0, 1.0) * jnp.array([0.004, 0.004, 0.002]),
        "grasp_yaw": yaw + uniform(keys[4], (), -0.06, 0.06),
        "arc": uniform(keys[5], (3,), -1.0, 1.0) * jnp.array([0.03, 0.05, 0.0]) + jnp.array([0.0, 0.0, 0.04]),
        "drift_phase": uniform(keys[6], (3,), 0.0, 2 * np.pi),
        "drift_freq": uniform(keys[7], (3,), 0.2, 0.6),
        "gesture_seen": state_info["script"].onset + env.identity.move_s,
        "start_tcp": state_obs["proprio"][:3],
    }


def _pick_plan(params, time, t0):
    """Tool position, yaw weight and synergy weights of the pick motion, starting at t0."""
    speed = params["speed"]
    t_reach, t_down, t_close, t_lift = 1.3 / speed, 0.8 / speed, 0.6, 1.0 / speed
    grasp = params["grasp_pos"]
    above = grasp + jnp.array([0.0, 0.0, 0.10])
    lifted = jnp.array([grasp[0] - 0.04, grasp[1] * 0.8, LIFT_Z])
    t1, t2, t3, t4 = t0 + t_reach, t0 + t_reach + t_down, t0 + t_reach + t_down + t_close, t0 + t_reach + t_down + t_close + t_lift
    s_reach = (time - t0) / t_reach
    pos = _segment(params["start_tcp"], above, s_reach, params["arc"])
    pos = jnp.where(time > t1, _segment(above, grasp, (time - t1) / t_down, 0.0), pos)
    pos = jnp.where(time > t3, _segment(grasp, lifted, (time - t3) / t_lift, 0.0), pos)
    # The wrist stops turning once the fingers start to close: a cube held while the wrist still
    # turns twists in the hand (pick_then_pass B, 20 seeds: 2 dropped without this stop, 1 with it).
    yaw_w = yaw_weight(jnp.minimum(time, t2) - t0)
    w_close = _smooth((time - t2) / t_close)
    weights = _OPEN_W + _smooth(s_reach) * (_PRESHAPE_W - _OPEN_W)
    weights = weights + w_close * (_GRASP_W - weights)
    return pos, yaw_w, weights, t4


def _palm_normal(keypoints):
    """Unit normal of the collaborator's palm plane from its wrist, index and little MCP keypoints."""
    normal = jnp.cross(keypoints[5] - keypoints[0], keypoints[17] - keypoints[0])
    return normal / jnp.linalg.norm(normal)


def _tilt_quat(normal, weight):
    """The world rotation that turns +z toward ``normal`` by ``weight`` of the full angle."""
    axis = jnp.cross(jnp.array([0.0, 0.0, 1.0]), normal)
    sin = jnp.linalg.norm(axis)
    angle = jnp.arctan2(sin, normal[2])
    return rotvec_to_quat(weight * angle / jnp.maximum(sin, 1e-9) * axis)


def _pass_plan(params, obs, info, time, t0, start_pos, palm_half_z):
    """Tool position, tilt and synergy weights of carrying the cube over the palm and releasing it.

    The operator tilts the cube so that its bottom face is parallel to the offered palm (a tilted
    palm would otherwise catch it on an edge and tip it over), lowers it along the palm's normal
    to just above the palm, opens the hand by extending the digits (no spread: a sideways sweep of
    a finger still touching the cube pushes it off), and withdraws straight up.
    """
    speed = params["speed"]
    t_carry, t_lower, t_open = 2.0 / speed, 1.0 / speed, 0.7
    normal = _palm_normal(obs["keypoints"])
    # The operator watches the held cube and centres *it* (not the hand) over the palm; the
    # correction is the cube's offset in the hand, bounded so a lost cube cannot drag the hand.
    held = jnp.where(info["target"] == 0, obs["cube_pos"][0], obs["cube_pos"][1]) - obs["proprio"][:3]
    held = jnp.where(jnp.linalg.norm(held) < 0.08, held, 0.0)
    palm = obs["palm_pos"] - jnp.where(time < t0 + t_carry + t_lower + t_open, held, 0.0)
    # Release with the cube's bottom face 4 mm above the palm's surface.
    release = palm + normal * (palm_half_z + scene.CUBE_HALF + 0.004)
    above = release + normal * 0.08
    top_z = release[2:3] + 0.15
    t1, t2, t3 = t0 + t_carry, t0 + t_carry + t_lower, t0 + t_carry + t_lower + t_open
    pos = _segment(start_pos, above, (time - t0) / t_carry, params["arc"] * jnp.array([1.0, 1.0, 0.5]))
    pos = jnp.where(time > t1, _segment(above, release, (time - t1) / t_lower, 0.0), pos)
    # Withdraw straight up from wherever the hand is: the cube-centring offset above vanishes once
    # the cube is out of the hand, and a sideways move would sweep the cube off the palm.
    up = jnp.concatenate([obs["proprio"][:2], jnp.minimum(obs["proprio"][2:3] + 0.04, top_z)])
    pos = jnp.where(time > t3, up, pos)
    tilt = _tilt_quat(normal, _smooth((time - t0) / t_carry))
    w_open = _smooth((time - t2) / t_open)
    weights = _GRASP_W + w_open * (_RELEASE_W - _GRASP_W)
    return pos, tilt, weights


def act(env: Env, params: dict, obs: dict, info: dict) -> jax.Array:
    """The raw 23-D command for one world at obs["time"]."""
    time = obs["time"]
    t_start = params["gesture_seen"] + params["reaction"]
    yaw_w = 1.0
    tilt = jnp.array([1.0, 0.0, 0.0, 0.0])
    palm_half_z = float(collaborator.PALM_BOX_HALF[2] * env.identity.hand_scale)
    if env.task.gesture == "palm":
        pos, tilt, weights = _pass_plan(params, obs, info, time, t_start, params["start_tcp"], palm_half_z)
    else:
        pos, yaw_w, weights, t_lifted = _pick_plan(params, time, t_start)
        if env.task.gesture == "point_then_palm":
            # The palm is offered after the lift; start once it is there and seen.
            t_pass = jnp.maximum(info["switch_time"] + env.identity.move_s + params["reaction"], t_lifted)
            lifted = jnp.array([params["grasp_pos"][0] - 0.04, params["grasp_pos"][1] * 0.8, LIFT_Z])
            pass_pos, pass_tilt, pass_weights = _pass_plan(params, obs, info, time, t_pass, lifted, palm_half_z)
            passing = time > t_pass
            pos = jnp.where(passing, pass_pos, pos)
            tilt = jnp.where(passing, pass_tilt, tilt)
            weights = jnp.where(passing, pass_weights, weights)
    quat = quat_mul(tilt, quat_mul(yaw_quat(yaw_w * params["grasp_yaw"]), jnp.asarray(DOWN)))
    drift = 0.06 * jnp.sin(2 * np.pi * params["drift_freq"] * time + params["drift_phase"])
    step_key = jax.random.fold_in(params["rng"], jnp.round(time * 1000.0).astype(jnp.int32))
    jitter = 0.012 * jax.random.normal(step_key, (hand.NUM_JOINTS,))
    hand_cmd = hand.posture(weights + drift) + jitter
    return jnp.concatenate([pos, quat, hand_cmd])


class Teleop:
    """The teleoperator as a batched policy on the env's State: ``actions = teleop(params, state)``."""

    def __init__(self, env: Env):
        self.env = env
        self._init = jax.jit(jax.vmap(lambda rng, obs, info: init(env, rng, obs, info)))
        self._act = jax.jit(jax.vmap(lambda params, obs, info: act(env, params, obs, info)))

    def init(self, rng: jax.Array, state) -> dict:
        """Per-episode parameters for a batch of worlds from keys [W] and the reset State."""
        return self._init(rng, state.obs, state.info)

    def __call__(self, params: dict, state) -> jax.Array:
        """Raw actions [W, 23]."""
        return self._act(params, state.obs, state.info)
