"""Resampling onto the 10 Hz grid and keypoint projection, against closed-form values."""

import numpy as np
import pytest

from vla_jax.data import sync
from vla_jax.data.labels import hand_keypoints_2d, project_points
from vla_jax.data.recording import CameraSpec


def jittered(rate, duration, rng):
    t = np.arange(int(duration * rate) + 1) / rate + rng.uniform(-0.3, 0.3, int(duration * rate) + 1) / rate
    t[0] = 0.0
    return np.sort(t)


def test_ramp_at_100hz_with_jitter_resampled_at_10hz_is_the_ramp():
    rng = np.random.default_rng(0)
    t = jittered(100.0, 2.0, rng)
    x = np.stack([3.0 * t - 1.0, -0.5 * t], axis=1)
    ticks = sync.tick_grid([t], 10.0)
    np.testing.assert_allclose(ticks, np.arange(len(ticks)) / 10.0, atol=1e-12)
    assert ticks[-1] <= t[-1] and len(ticks) == int(np.floor(t[-1] * 10 + 1e-9)) + 1
    np.testing.assert_allclose(sync.interp_linear(t, x, ticks),
                               np.stack([3.0 * ticks - 1.0, -0.5 * ticks], axis=1), atol=1e-12)


def test_tick_grid_spans_the_overlap_of_all_streams():
    ticks = sync.tick_grid([np.array([0.05, 1.0, 2.0]), np.array([0.2, 1.26])], 10.0)
    np.testing.assert_allclose(ticks, 0.2 + np.arange(11) / 10.0)


def quat_z(angle):
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def test_slerp_midpoint_and_quarter():
    q0, q1 = quat_z(0.0), quat_z(np.pi / 2)
    np.testing.assert_allclose(sync.slerp(q0, q1, 0.5), quat_z(np.pi / 4), atol=1e-12)
    np.testing.assert_allclose(sync.slerp(q0, q1, 0.25), quat_z(np.pi / 8), atol=1e-12)
    np.testing.assert_allclose(sync.slerp(q0, q1, 1.0), q1, atol=1e-12)


def test_slerp_takes_the_shorter_arc_and_handles_equal_quaternions():
    q0, q1 = quat_z(0.0), -quat_z(np.pi / 2)  # -q is the same rotation
    mid = sync.slerp(q0, q1, 0.5)
    np.testing.assert_allclose(np.abs(mid @ quat_z(np.pi / 4)), 1.0, atol=1e-12)
    np.testing.assert_allclose(sync.slerp(q0, q0, 0.3), q0, atol=1e-12)


def test_interp_quat_follows_constant_angular_velocity():
    t = np.array([0.0, 0.13, 0.31, 0.5])
    q = np.stack([quat_z(0.8 * ti) for ti in t])
    query = np.array([0.05, 0.2, 0.45])
    expected = np.stack([quat_z(0.8 * ti) for ti in query])
    np.testing.assert_allclose(sync.interp_quat(t, q, query), expected, atol=1e-12)


def test_latest_frame_at_or_before_the_tick():
    frames = np.array([0.0, 0.033, 0.067, 0.1, 0.133])
    np.testing.assert_array_equal(sync.latest_at_or_before(frames, np.array([0.0, 0.05, 0.1, 0.2])), [0, 1, 3, 4])
    with pytest.raises(ValueError):
        sync.latest_at_or_before(frames, np.array([-0.1]))


def test_interp_within_marks_gaps_and_outside_as_unknown():
    t = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    x = t[:, None] * 2.0
    values, known = sync.interp_within(t, x, np.array([0.05, 0.5, 1.05, 1.2]), max_gap_s=0.25)
    np.testing.assert_array_equal(known, [True, False, True, False])
    np.testing.assert_allclose(values[[0, 2], 0], [0.1, 2.1])


def test_projection_matches_a_hand_computed_pinhole():
    # Camera at (0, 0, -2) looking along world +z with world axes = camera axes.
    pose = np.eye(4)
    pose[2, 3] = -2.0
    cam = CameraSpec("front", 200, 100, fx=100.0, fy=50.0, cx=100.0, cy=50.0, world_from_camera=pose)
    points = np.array([[0.0, 0.0, 0.0], [0.4, -0.2, 2.0]])
    uv, z = project_points(points, pose, cam)
    # (u, v) = (fx x / z + cx, fy y / z + cy): (100, 50) and (100 * 0.4 / 4 + 100, 50 * -0.2 / 4 + 50)
    np.testing.assert_allclose(z, [2.0, 4.0])
    np.testing.assert_allclose(uv, [[100 / 200, 50 / 100], [110 / 200, 47.5 / 100]])


def test_projection_with_a_rotated_camera_and_visibility():
    # Camera at the origin rotated 90 degrees about world z: camera x = world y, camera y = -world x.
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cam = CameraSpec("top", 100, 100, 100.0, 100.0, 50.0, 50.0, pose)
    hand = np.tile([0.1, 0.2, 1.0], (21, 1))  # camera coordinates (0.2, -0.1, 1.0)
    uv, visible = hand_keypoints_2d(hand, True, pose, cam)
    assert visible
    np.testing.assert_allclose(uv[0], [(100 * 0.2 + 50) / 100, (100 * -0.1 + 50) / 100], rtol=1e-6)
    behind = hand * np.array([1, 1, -1])
    assert not hand_keypoints_2d(behind, True, pose, cam)[1]
    outside = hand + np.array([0.0, 1.0, 0.0])  # u = 100 * 1.2 + 50 > 100 pixels
    assert not hand_keypoints_2d(outside, True, pose, cam)[1]
    uv_unknown, visible_unknown = hand_keypoints_2d(hand, False, pose, cam)
    assert not visible_unknown and not uv_unknown.any()
