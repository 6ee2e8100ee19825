"""Rendering and camera geometry: a keypoint site projected with the closed-form pinhole model
(our intrinsics and world_from_camera) lands where the renderer draws it, in every camera that
sees it; the keypoints in the observation are exactly the rendered sites."""

import os
import pathlib
import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest

from vla_jax.data.labels import project_points
from vla_jax.rig import CAMERAS
from vla_jax.sim import scene
from vla_jax.sim.env import make_env
from vla_jax.sim.render import SceneRenderer

SIZE = 200


@pytest.fixture(scope="module")
def pointing_state():
    env = make_env("pick", "A", "mujoco")
    state = env.reset(jax.random.split(jax.random.key(3), 1))
    # Three seconds in, the collaborator is pointing (rest -> gesture takes about 1.5 s); the
    # robot holds its pose (commanding the measured pose and hand joints).
    hold = state.obs["proprio"]
    for _ in range(30):
        state = env.step(state, hold)
    return env, state


def _marker_model(env, keypoint: int) -> mujoco.MjModel:
    """The scene with every geom hidden and one keypoint site drawn as a magenta sphere."""
    model = scene.build_model("A").__copy__()
    model.geom_rgba[:, 3] = 0.0
    model.site_rgba[:, 3] = 0.0
    site = model.site(f"kp_{keypoint}").id
    model.site_rgba[site] = (1.0, 0.0, 1.0, 1.0)
    model.site_size[site, 0] = 0.012
    return model


@pytest.mark.parametrize("keypoint", [0, 8, 12])
def test_keypoint_projection_matches_render(pointing_state, keypoint):
    env, state = pointing_state
    qpos, mocap_pos, mocap_quat = env.scene_pose(state)
    renderer = SceneRenderer(_marker_model(env, keypoint), SIZE, SIZE)
    renderer.set_pose(qpos[0], mocap_pos[0], mocap_quat[0])
    images = renderer.render_cameras()
    poses = renderer.camera_poses()
    point = np.asarray(state.obs["keypoints"][0, keypoint], np.float64)
    checked = 0
    for name, image in zip(CAMERAS, images):
        normalised, depth = project_points(point[None], poses[name], renderer.intrinsics[name])
        uv = normalised * SIZE  # pixels (square images)
        inside = depth[0] > 0 and np.all((uv[0] > 4) & (uv[0] < SIZE - 4))
        mask = (image[..., 0] > 80) & (image[..., 2] > 80) & (image[..., 1] < 40)
        if not inside:
            continue
        assert mask.sum() >= 3, f"{name}: keypoint {keypoint} projects inside the image but is not drawn"
        rows, cols = np.nonzero(mask)
        # Pixel i covers [i, i + 1): its centre is at i + 0.5 (the recordings' convention).
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
        np.testing.assert_allclose(centroid, uv[0], atol=1.0, err_msg=name)
        checked += 1
    renderer.close()
    assert checked >= 2  # front and top always see the pointing hand


def test_observed_keypoints_are_the_mocap_sites(pointing_state):
    env, state = pointing_state
    qpos, mocap_pos, mocap_quat = env.scene_pose(state)
    model = scene.build_model("A")
    data = mujoco.MjData(model)
    data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = qpos[0], mocap_pos[0], mocap_quat[0]
    mujoco.mj_kinematics(model, data)
    sites = np.stack([data.site(f"kp_{i}").xpos for i in range(21)])
    np.testing.assert_allclose(sites, np.asarray(state.obs["keypoints"][0]), atol=1e-6)


def test_fixed_camera_pose_follows_opencv_convention(pointing_state):
    env, state = pointing_state
    renderer = SceneRenderer(scene.build_model("A"), 64, 64)
    renderer.set_pose(*(x[0] for x in env.scene_pose(state)))
    pose = renderer.camera_poses()["top"]
    # The top camera looks straight down: its optical axis (OpenCV +z) is world -z.
    np.testing.assert_allclose(pose[:3, 2], [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    image = renderer.render_cameras(("top",))
    assert image.shape == (1, 64, 64, 3) and image.dtype == np.uint8 and image.std() > 5
    renderer.close()


def test_the_entry_points_render_headless_without_mujoco_gl_set():
    """`python experiments/run.py` imports MuJoCo long before its closed loop renders; the package
    chooses EGL before any module can import it (the suite's conftest sets it, so a subprocess)."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = ("import sys; sys.argv = ['run.py']; import experiments.run, os; from vla_jax.sim import scene; "
            "from vla_jax.sim.render import SceneRenderer; SceneRenderer(scene.build_model('A'), 16, 16); "
            "print(os.environ['MUJOCO_GL'])")
    done = subprocess.run([sys.executable, "-c", code], cwd=pathlib.Path(__file__).parent.parent, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "egl", done.stderr[-2000:]
