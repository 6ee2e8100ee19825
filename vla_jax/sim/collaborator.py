"""The human collaborator: a kinematic forearm and hand (mocap bodies) with the 21 MediaPipe
keypoints as sites, several identities, and the gesture script as a pure JAX function of time.

Hand frame of the collaborator: wrist at the origin, fingers along +x, palm normal +z, thumb on
the -y side (a right hand). Keypoints follow MediaPipe's order: 0 wrist; thumb 1-4 (CMC, MCP, IP,
tip); index 5-8, middle 9-12, ring 13-16, little 17-20 (MCP, PIP, DIP, tip).

The script: the hand rests near the collaborator's body, then (after a reaction delay) moves
along an arched path to the gesture: a point at the target cube (index-finger or whole-hand, by
identity) or an offered palm (height and tilt by identity). In ``pick_then_pass`` the hand
changes from pointing to the offered palm once the task says so (``switch_time``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.rig import NUM_KEYPOINTS
from vla_jax.sim.kinematics import mat_to_quat

# MediaPipe bones (parent, child): the capsules drawn between keypoints.
BONES = tuple(
    (0 if j == 0 else base + j - 1, base + j)
    for base in (1, 5, 9, 13, 17)
    for j in range(4)
)
# Per digit (thumb, index, middle, ring, little): base position in the hand frame at scale 1,
# bone lengths, and the splay angle of the digit's direction in the palm plane.
_DIGIT_BASE = np.array([[0.025, -0.022, -0.005], [0.090, -0.027, 0.0], [0.093, -0.007, 0.0], [0.089, 0.012, 0.0], [0.081, 0.030, 0.0]])
_DIGIT_BONES = np.array([[0.0, 0.038, 0.032, 0.028], [0.0, 0.040, 0.025, 0.022], [0.0, 0.045, 0.028, 0.024], [0.0, 0.042, 0.026, 0.022], [0.0, 0.033, 0.020, 0.019]])
_DIGIT_SPLAY = np.array([-0.75, -0.08, 0.0, 0.07, 0.16])
PALM_BOX_HALF = np.array([0.048, 0.042, 0.012])  # at scale 1, centred at (0.05, 0, -0.012)
FOREARM_LENGTH = 0.26


@dataclasses.dataclass(frozen=True)
class Identity:
    """One collaborator: what differs between people that the policy could overfit to."""

    name: str
    hand_scale: float  # 1.0 = an adult hand of ~18 cm
    skin_rgba: tuple[float, float, float, float]
    point_style: str  # "index": index-finger point; "hand": whole-hand point
    palm_height: float  # offered palm height above the table, metres
    palm_tilt: float  # palm roll about the forearm axis when offered, radians
    approach_side: float  # -1 from the robot's right, +1 from its left, 0 straight
    arc_height: float  # how high the approach path arches, metres
    reaction_s: float  # delay before the gesture starts
    move_s: float  # duration of the approach


IDENTITIES = {
    "A": Identity("A", 1.00, (0.87, 0.68, 0.55, 1.0), "index", 0.16, 0.10, 1.0, 0.08, 0.5, 1.0),
    "B": Identity("B", 0.86, (0.45, 0.30, 0.20, 1.0), "hand", 0.22, 0.35, -1.0, 0.15, 0.8, 1.4),
    "C": Identity("C", 1.13, (0.96, 0.83, 0.74, 1.0), "index", 0.12, -0.15, 0.0, 0.03, 0.3, 0.7),
}


def get_identity(name: str) -> Identity:
    if name not in IDENTITIES:
        raise ValueError(f"collaborator: unknown identity {name!r}; expected one of {sorted(IDENTITIES)}")
    return IDENTITIES[name]


def _curls(identity: Identity, gesture: str) -> np.ndarray:
    """Flexion per digit joint [5, 3] (radians, toward the palm) of a static gesture."""
    fist = np.array([1.2, 1.4, 1.1])
    open_hand = np.array([0.08, 0.1, 0.05])
    if gesture == "point" and identity.point_style == "index":
        return np.stack([np.array([0.5, 0.6, 0.4]), open_hand * 0.3, fist, fist, fist])
    return np.tile(open_hand, (5, 1))  # whole-hand point, offered palm and rest are open hands


def local_keypoints(identity: Identity, curls: jax.Array) -> jax.Array:
    """Keypoints [21, 3] in the hand frame for digit flexions curls [5, 3]."""
    scale = identity.hand_scale
    points = [jnp.zeros(3)]
    for digit in range(5):
        base = jnp.asarray(_DIGIT_BASE[digit] * scale)
        splay = _DIGIT_SPLAY[digit]
        direction_xy = jnp.array([np.cos(splay), np.sin(splay)])
        angle = 0.0
        point = base
        points.append(point)
        for joint in range(3):
            angle = angle + curls[digit, joint]
            # Flexion rotates the digit from the palm plane toward the palm normal (+z).
            step = jnp.concatenate([direction_xy * jnp.cos(angle), jnp.sin(angle)[None]])
            point = point + _DIGIT_BONES[digit, joint + 1] * scale * step
            points.append(point)
    return jnp.stack(points)


def _frame(forward: jax.Array, up_hint: jax.Array) -> jax.Array:
    """Rotation with x = forward and z as close to up_hint as orthogonality allows."""
    x = forward / jnp.linalg.norm(forward)
    z = up_hint - jnp.dot(up_hint, x) * x
    z = z / jnp.linalg.norm(z)
    return jnp.stack([x, jnp.cross(z, x), z], axis=1)


def _roll(rot: jax.Array, angle: float) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return rot @ jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _smooth(s):
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


@dataclasses.dataclass(frozen=True)
class Script:
    """Where the gestures are for one episode (arrays, so scripts vmap over worlds)."""

    rest_pos: jax.Array  # [3] wrist at rest
    target_pos: jax.Array  # [3] the cube pointed at
    palm_pos: jax.Array  # [3] palm centre when offered
    onset: jax.Array  # [] seconds: the gesture starts moving
    sway_phase: jax.Array  # [3] phases of the slow human sway


jax.tree_util.register_dataclass(Script, data_fields=[f.name for f in dataclasses.fields(Script)], meta_fields=[])


def sample_script(identity: Identity, rng: jax.Array, target_pos: jax.Array, palm_xy: jax.Array) -> Script:
    """Episode randomisation: rest position, onset jitter, sway phases (target and palm given)."""
    k_rest, k_onset, k_phase = jax.random.split(rng, 3)
    rest = jnp.array([1.28, 0.25 * identity.approach_side, 0.02]) + jax.random.uniform(k_rest, (3,), minval=-0.04, maxval=0.04)
    palm = jnp.array([palm_xy[0], palm_xy[1], identity.palm_height])
    onset = identity.reaction_s + jax.random.uniform(k_onset, (), minval=0.0, maxval=0.4)
    return Script(rest, target_pos, palm, onset, jax.random.uniform(k_phase, (3,), maxval=2 * np.pi))


def _gesture_pose(identity: Identity, script: Script, gesture: str):
    """Wrist position [3], rotation [3, 3] and digit flexions [5, 3] of a held gesture."""
    if gesture == "point":
        # Hover ~25 cm from the cube toward the collaborator and 20 cm up, pointing at it.
        wrist = script.target_pos + jnp.array([0.30, 0.05 * identity.approach_side, 0.22])
        rot = _frame(script.target_pos - wrist, jnp.array([0.0, 0.0, -1.0]))
    else:  # palm: facing up, fingers toward the robot
        rot = _roll(_frame(jnp.array([-1.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 1.0])), identity.palm_tilt)
        wrist = script.palm_pos - rot @ jnp.array([0.05 * identity.hand_scale, 0.0, -0.012 * identity.hand_scale])
    return wrist, rot, jnp.asarray(_curls(identity, gesture))


def _rest_pose(identity: Identity, script: Script):
    rot = _frame(jnp.array([-0.3, 0.0, -1.0]), jnp.array([1.0, 0.0, 0.0]))
    return script.rest_pos, rot, jnp.asarray(_curls(identity, "rest"))


def _blend(a, b, s, arc):
    """Interpolate two poses; the position follows an arched path of height ``arc``."""
    w = _smooth(s)
    pos = a[0] + w * (b[0] - a[0]) + jnp.array([0.0, 0.0, arc]) * jnp.sin(np.pi * jnp.clip(s, 0, 1))
    rot = _frame((1 - w) * a[1][:, 0] + w * b[1][:, 0], (1 - w) * a[1][:, 2] + w * b[1][:, 2])
    return pos, rot, (1 - w) * a[2] + w * b[2]


def hand_pose(identity: Identity, script: Script, gesture: str, time: jax.Array, switch_time: jax.Array):
    """Wrist position [3], rotation [3, 3], digit flexions [5, 3] at ``time``.

    ``gesture`` is "point" or "palm"; "point_then_palm" points and turns into the offered palm at
    ``switch_time`` (inf: never).
    """
    rest = _rest_pose(identity, script)
    first = "palm" if gesture == "palm" else "point"
    pose = _blend(rest, _gesture_pose(identity, script, first), (time - script.onset) / identity.move_s, identity.arc_height)
    if gesture == "point_then_palm":
        palm = _gesture_pose(identity, script, "palm")
        pose = _blend(pose, palm, (time - switch_time) / identity.move_s, 0.03)
    sway = 0.004 * jnp.sin(2 * np.pi * 0.4 * time + script.sway_phase)
    return pose[0] + sway, pose[1], pose[2]


def world_keypoints(identity: Identity, pose) -> jax.Array:
    """The 21 keypoints [21, 3] in the world frame, metres."""
    wrist, rot, curls = pose
    return wrist + local_keypoints(identity, curls) @ rot.T


def _z_to(direction):
    """Quaternion rotating +z onto ``direction`` (capsules are along their local z)."""
    z = direction / jnp.linalg.norm(direction)
    helper = jnp.where(jnp.abs(z[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    x = jnp.cross(helper, z)
    x = x / jnp.linalg.norm(x)
    return mat_to_quat(jnp.stack([x, jnp.cross(z, x), z], axis=1))


def mocap_targets(identity: Identity, pose) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mocap positions [M, 3] and quaternions [M, 4] in scene order, and the keypoints [21, 3].

    Scene order: 21 keypoint bodies, then one body per bone, then the palm box, then the forearm.
    """
    wrist, rot, _ = pose
    keypoints = world_keypoints(identity, pose)
    unit = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (NUM_KEYPOINTS, 1))
    bone_pos = jnp.stack([(keypoints[a] + keypoints[b]) / 2 for a, b in BONES])
    bone_quat = jnp.stack([_z_to(keypoints[b] - keypoints[a]) for a, b in BONES])
    hand_quat = mat_to_quat(rot)
    scale = identity.hand_scale
    palm_pos = wrist + rot @ jnp.array([0.05 * scale, 0.0, -0.012 * scale])
    forearm_pos = wrist - rot[:, 0] * (FOREARM_LENGTH / 2)
    forearm_quat = _z_to(rot[:, 0])
    pos = jnp.concatenate([keypoints, bone_pos, palm_pos[None], forearm_pos[None]])
    quat = jnp.concatenate([unit, bone_quat, hand_quat[None], forearm_quat[None]])
    return pos, quat, keypoints


def collaborator_xml(identity: Identity) -> str:
    """Mocap bodies of the collaborator (worldbody children), in ``mocap_targets`` order."""
    scale = identity.hand_scale
    rgba = " ".join(f"{c:.3f}" for c in identity.skin_rgba)
    rest_local = np.asarray(local_keypoints(identity, jnp.asarray(_curls(identity, "rest"))))
    xml = ""
    for i in range(NUM_KEYPOINTS):
        xml += (
            f'<body name="kp_{i}" mocap="true"><site name="kp_{i}" size="0.004" rgba="1 0 1 0"/>'
            f'<geom type="sphere" size="{0.009 * scale:.4f}" rgba="{rgba}" contype="0" conaffinity="0"/></body>'
        )
    for j, (a, b) in enumerate(BONES):
        half = np.linalg.norm(rest_local[b] - rest_local[a]) / 2
        xml += (
            f'<body name="bone_{j}" mocap="true"><geom type="capsule" size="{0.0085 * scale:.4f} {half:.4f}" '
            f'rgba="{rgba}" contype="0" conaffinity="0"/></body>'
        )
    px, py, pz = PALM_BOX_HALF * scale
    xml += (
        f'<body name="collab_palm" mocap="true"><geom name="collab_palm" type="box" size="{px:.4f} {py:.4f} {pz:.4f}" '
        f'rgba="{rgba}" contype="0" conaffinity="0"/></body>'
        f'<body name="collab_forearm" mocap="true"><geom type="capsule" size="{0.032 * scale:.4f} {FOREARM_LENGTH / 2:.4f}" '
        f'rgba="{rgba}" contype="0" conaffinity="0"/></body>'
    )
    return xml
