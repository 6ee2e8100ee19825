"""A generated demonstration is a valid raw recording (the data pipeline's reader validates it)
that post-processes into a trajectory, with the streams at their native rates."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json

import h5py
import numpy as np
import pytest

from vla_jax.data.postprocess import PostprocessConfig, process_recording
from vla_jax.data.recording import read_recording
from vla_jax.sim import generate


def test_generated_pick_recording_validates_and_postprocesses(tmp_path):
    results = generate.generate("pick", "A", tmp_path, targets=[1], workers=1, image_size=32, seed=5)
    assert results[0]["success"] and results[0]["path"]
    recording = read_recording(results[0]["path"])
    assert recording.complete and recording.meta.target_cube == 1
    assert recording.meta.prompt == "pick up the cube the person is pointing at"
    assert "red" not in recording.meta.prompt and "blue" not in recording.meta.prompt
    rates = {
        "state": 1 / np.median(np.diff(recording.state_t)),
        "action": 1 / np.median(np.diff(recording.action_t)),
        "front": 1 / np.median(np.diff(recording.cameras["front"].timestamps)),
    }
    assert rates["state"] == pytest.approx(100, rel=0.02)
    assert rates["action"] == pytest.approx(50, rel=0.02)
    assert rates["front"] == pytest.approx(30, rel=0.15)
    with h5py.File(results[0]["path"]) as f:
        extra = json.loads(f.attrs["extra_json"])
    assert extra["success"] and extra["seed"] >= 5
    trajectory = process_recording(recording, PostprocessConfig())
    assert len(trajectory) >= 16
    assert np.asarray(trajectory.keypoints_visible).any()  # the pointing hand is labelled


def test_episode_targets_follow_the_paper_preset():
    assert generate.episode_targets("pass", None, "paper").count(0) == 200
    assert generate.episode_targets("pass", None, "paper").count(1) == 60
    assert generate.episode_targets("pick", 4, None) == [0, 1, 0, 1]
    with pytest.raises(ValueError, match="--episodes"):
        generate.episode_targets("pick", None, None)
