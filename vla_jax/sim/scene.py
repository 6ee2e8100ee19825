"""The rig as MJCF generated in Python: Panda-kinematics arm, 16-joint hand, table, two cubes,
four cameras and the collaborator's mocap hand. Everything is a capsule, box or sphere (MJX
rejects cylinder-box pairs), and only explicitly listed contact pairs collide (MJX's cost grows
with every colliding pair; see docs/SIM.md for the list and the solver settings).

Layout: world frame = robot base frame, z up, the table top at z = 0, the arm base at the origin,
the collaborator across the table at +x. qpos = [arm 7, hand 16, red cube free joint 7, blue 7].
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from vla_jax.sim import collaborator, hand, kinematics

CUBE_NAMES = ("cube_red", "cube_blue")
CUBE_HALF = 0.025
CUBE_MASS = 0.06
TIMESTEP = 0.002
ARM_QPOS = slice(0, 7)
HAND_QPOS = slice(7, 23)
CUBE_QPOS = (slice(23, 30), slice(30, 37))
# Contact friction (sliding, torsional, rolling) of every finger-cube pair: rubber-like pads.
GRIP_FRICTION = "1.5 1.5 0.02 0.0001 0.0001"
# name: (position, look-at point, up hint, vertical field of view in degrees); hand cameras are in
# the hand frame, the others in the world frame.
CAMERA_LAYOUT = {
    "hand_left": ((0.0, 0.06, 0.0), (0.0, 0.0, 0.16), (1.0, 0.0, 0.0), 80.0),
    "hand_right": ((0.0, -0.06, 0.0), (0.0, 0.0, 0.16), (1.0, 0.0, 0.0), 80.0),
    "front": ((1.25, -0.65, 0.55), (0.55, 0.0, 0.08), (0.0, 0.0, 1.0), 55.0),
    "top": ((0.55, 0.0, 1.30), (0.55, 0.0, 0.0), (1.0, 0.0, 0.0), 60.0),
}


def _xyaxes(position, target, up) -> str:
    """MJCF camera ``xyaxes``: MuJoCo cameras look along their -z with y up."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *cam_up))


def _camera(name: str) -> str:
    position, target, up, fovy = CAMERA_LAYOUT[name]
    pos = " ".join(f"{v:.4f}" for v in position)
    return f'<camera name="{name}" pos="{pos}" xyaxes="{_xyaxes(position, target, up)}" fovy="{fovy}"/>'


def _fmt(values) -> str:
    return " ".join(f"{v:.6f}" for v in values)


def _arm_xml() -> str:
    """Nested link bodies placed from the DH table; the flange carries the hand."""
    xml = ""
    closing = ""
    dh = kinematics.PANDA_DH
    for i in range(7):
        pos, quat = kinematics.body_offset(*dh[i][[0, 1, 2]])
        child_pos, _ = kinematics.body_offset(*dh[i + 1][[0, 1, 2]])
        if np.linalg.norm(child_pos) > 1e-6:
            link = f'<geom type="capsule" fromto="0 0 0 {_fmt(child_pos)}" size="0.055" class="arm_geom"/>'
        else:
            link = '<geom type="sphere" size="0.065" class="arm_geom"/>'
        xml += (
            f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">'
            f'<joint name="joint{i + 1}" range="{kinematics.PANDA_LOWER[i]} {kinematics.PANDA_UPPER[i]}" class="arm"/>'
            + link
        )
        closing += "</body>"
    flange_pos, flange_quat = kinematics.body_offset(*dh[7])
    yaw = kinematics.HAND_MOUNT_YAW
    hand_body = (
        f'<body name="flange" pos="{_fmt(flange_pos)}" quat="{_fmt(flange_quat)}" gravcomp="1">'
        f'<body name="hand" quat="{np.cos(yaw / 2):.6f} 0 0 {np.sin(yaw / 2):.6f}" gravcomp="1">'
        f'<site name="tcp" pos="{_fmt(kinematics.TCP_OFFSET)}" size="0.005" rgba="0 1 0 0"/>'
        + hand.hand_xml()
        + _camera("hand_left")
        + _camera("hand_right")
        + "</body></body>"
    )
    return xml + hand_body + closing


def _contact_pairs() -> str:
    pairs = ""
    for cube in CUBE_NAMES:
        for geom in hand.CONTACT_GEOMS:
            pairs += f'<pair geom1="{geom}" geom2="{cube}" condim="4" friction="{GRIP_FRICTION}"/>'
        pairs += f'<pair geom1="{cube}" geom2="table" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>'
        pairs += f'<pair geom1="{cube}" geom2="collab_palm" condim="4" friction="{GRIP_FRICTION}"/>'
    pairs += f'<pair geom1="{CUBE_NAMES[0]}" geom2="{CUBE_NAMES[1]}" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>'
    for digit in ("thumb",) + hand.FINGERS:
        pairs += f'<pair geom1="{digit}_dist" geom2="table" condim="3"/>'
    return pairs


def build_mjcf(identity_name: str = "A") -> str:
    """The whole scene for one collaborator identity (hand size and skin are model constants)."""
    identity = collaborator.get_identity(identity_name)
    arm_act = "".join(
        f'<position name="act_joint{i + 1}" joint="joint{i + 1}" kp="{kp}" kv="{kv}" '
        f'ctrlrange="{kinematics.PANDA_LOWER[i]} {kinematics.PANDA_UPPER[i]}" forcerange="-87 87"/>'
        for i, (kp, kv) in enumerate([(600, 60)] * 4 + [(250, 20)] * 3)
    )
    hand_act = "".join(
        f'<position name="act_{name}" joint="{name}" kp="2.5" kv="0.05" '
        f'ctrlrange="{lo} {hi}" forcerange="-3 3"/>'
        for name, lo, hi in zip(hand.JOINT_NAMES, hand.JOINT_LOWER, hand.JOINT_UPPER)
    )
    cubes = "".join(
        f'<body name="{name}" pos="0.5 {0.1 - 0.2 * k} {CUBE_HALF}"><freejoint name="{name}"/>'
        f'<geom name="{name}" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="{CUBE_MASS}" '
        f'rgba="{rgba}"/></body>'
        for k, (name, rgba) in enumerate(zip(CUBE_NAMES, ("0.85 0.1 0.1 1", "0.1 0.2 0.85 1")))
    )
    xml = f"""<mujoco model="vla_jax_rig">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" solver="Newton" iterations="20" ls_iterations="10"
          cone="elliptic" impratio="5">
    <flag warmstart="enable"/>
  </option>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="640"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <default class="arm"><joint damping="5" armature="0.1"/></default>
    <default class="arm_geom"><geom rgba="0.92 0.92 0.94 1" density="300"/></default>
    <default class="finger"><joint damping="0.02" armature="0.002"/></default>
    <default class="hand_geom"><geom density="500"/></default>
  </default>
  <worldbody>
    <light name="sun" pos="0.5 0 2.0" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.55 0.55 0.55 1"/>
    <geom name="table" type="box" pos="0.55 0 -0.02" size="0.75 0.7 0.02" rgba="0.72 0.6 0.45 1"/>
    {_camera("front")}
    {_camera("top")}
    {_arm_xml()}
    {cubes}
    {collaborator.collaborator_xml(identity)}
  </worldbody>
  <contact>{_contact_pairs()}</contact>
  <actuator>{arm_act}{hand_act}</actuator>
</mujoco>"""
    return _set_hand_ranges(xml)


def _set_hand_ranges(xml: str) -> str:
    for name, lo, hi in zip(hand.JOINT_NAMES, hand.JOINT_LOWER, hand.JOINT_UPPER):
        xml = xml.replace(f'<joint name="{name}" ', f'<joint name="{name}" range="{lo} {hi}" ')
    return xml


@functools.lru_cache(maxsize=None)
def build_model(identity_name: str = "A") -> mujoco.MjModel:
    """Compiled MjModel of the scene (cached per identity; treat it as read-only)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(identity_name))
