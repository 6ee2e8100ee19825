"""Offscreen rendering of the four cameras with ``mujoco.Renderer``, and the cameras' pinhole
parameters in the OpenCV convention the recordings use.

Camera convention (recordings, labels, this module; docs/DATA.md): OpenCV pinhole, x right, y
down, z forward; pixel coordinates are continuous, column i covers u in [i, i + 1), so a point at
camera coordinates (x, y, z) lands at ``u = fx x / z + cx``, ``v = fy y / z + cy`` with the
principal point at the image centre ``cx = W / 2``, ``cy = H / 2`` (that is where OpenGL puts it).
MuJoCo's camera frame looks down its -z with y up; ``world_from_camera = [R_mj diag(1, -1, -1) | p]``.
MuJoCo's ``fovy`` is the vertical field of view and pixels are square: ``fx = fy = H / (2 tan(fovy / 2))``.

``vla_jax`` sets ``MUJOCO_GL=egl`` unless it is set (it must precede MuJoCo's first import). Shadows, reflections and
multisampling are off: they cost ~10x and the policy needs none of them (ENVIRONMENT.md).
"""

from __future__ import annotations

import mujoco
import numpy as np

from vla_jax.data.recording import CameraSpec
from vla_jax.rig import CAMERAS

OPENCV_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])


def intrinsics(model: mujoco.MjModel, camera: str, width: int, height: int) -> CameraSpec:
    """The camera's pinhole parameters as the recordings store them (no pose: see world_from_camera)."""
    fovy = np.deg2rad(model.cam(camera).fovy[0])
    focal = height / (2.0 * np.tan(fovy / 2.0))
    return CameraSpec(camera, width, height, focal, focal, width / 2.0, height / 2.0)


def world_from_camera(data: mujoco.MjData, camera: str) -> np.ndarray:
    """4x4 float64 OpenCV camera-to-world transform of a camera in a forwarded MjData."""
    pose = np.eye(4)
    pose[:3, :3] = data.cam(camera).xmat.reshape(3, 3) @ OPENCV_FROM_MUJOCO
    pose[:3, 3] = data.cam(camera).xpos
    return pose


class SceneRenderer:
    """Renders the four cameras of one model for any number of world configurations."""

    def __init__(self, model: mujoco.MjModel, width: int = 128, height: int = 128):
        self.model = model
        self.data = mujoco.MjData(model)
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.width, self.height = width, height
        self.intrinsics = {name: intrinsics(model, name, width, height) for name in CAMERAS}

    def set_pose(self, qpos: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray) -> None:
        self.data.qpos[:] = qpos
        self.data.mocap_pos[:] = mocap_pos
        self.data.mocap_quat[:] = mocap_quat
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def camera_poses(self) -> dict[str, np.ndarray]:
        """world_from_camera of each camera at the last ``set_pose``."""
        return {name: world_from_camera(self.data, name) for name in CAMERAS}

    def render_cameras(self, cameras=CAMERAS) -> np.ndarray:
        """uint8 [N, H, W, 3] at the last ``set_pose``."""
        images = []
        for name in cameras:
            self.renderer.update_scene(self.data, camera=name)
            images.append(self.renderer.render())
        return np.stack(images)

    def render_worlds(self, qpos: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray) -> np.ndarray:
        """uint8 [W, 4, H, W, 3] for world configurations with a leading axis W."""
        frames = []
        for w in range(qpos.shape[0]):
            self.set_pose(qpos[w], mocap_pos[w], mocap_quat[w])
            frames.append(self.render_cameras())
        return np.stack(frames)

    def close(self) -> None:
        self.renderer.close()


def render_states(env, states, renderer: SceneRenderer) -> np.ndarray:
    """The four camera images uint8 [W, 4, H, W, 3] of a batch of env States (either engine)."""
    return renderer.render_worlds(*env.scene_pose(states))
