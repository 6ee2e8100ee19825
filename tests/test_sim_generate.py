"""A generated demonstration is a valid raw recording (the data pipeline's reader validates it)
that post-processes into a trajectory, with the streams at their native rates."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json

import h5py
import numpy as np
import pytest

from vla_jax.data.postprocess import PostprocessConfig, process_recording
from vla_jax.data.recording import Recorder, read_recording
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


def test_dart_offsets_are_a_stationary_ou_process_of_the_given_std():
    dt = generate.COMMAND_EVERY / generate.STATE_HZ
    offsets = np.concatenate([generate.dart_offsets(np.random.default_rng(s), 2000, 0.01, dt) for s in range(8)])
    assert np.std(offsets) == pytest.approx(0.01, rel=0.1)
    # lag-k autocorrelation of an OU process: exp(-k dt / tau)
    series = offsets.reshape(8, 2000, 3)
    lag = 10
    corr = np.mean(series[:, lag:] * series[:, :-lag]) / np.mean(series**2)
    assert corr == pytest.approx(np.exp(-lag * dt / generate.DART_TIME_CONSTANT_S), abs=0.08)
    assert not np.any(generate.dart_offsets(np.random.default_rng(0), 10, 0.0, dt))


def test_dart_moves_the_arm_and_records_the_clean_commands(tmp_path):
    """The pick plan is a function of time and the episode's parameters, so the recorded commands
    (the labels) of one seed are the same with and without DART noise, while the arm, which
    executed the noisy commands, went elsewhere."""
    clean = generate.EpisodeRunner("pick", "A", 16)
    noisy = generate.EpisodeRunner("pick", "A", 16, dart_noise=0.02)
    recordings = {}
    for name, runner in (("clean", clean), ("noisy", noisy)):
        path = tmp_path / f"{name}.h5"
        runner.simulate(7, 0, lambda meta, path=path: Recorder(path, meta))
        recordings[name] = read_recording(path)
    n = min(len(recordings["clean"].action_t), len(recordings["noisy"].action_t))
    np.testing.assert_allclose(recordings["noisy"].action[:n], recordings["clean"].action[:n], atol=1e-5)
    m = min(len(recordings["clean"].state_t), len(recordings["noisy"].state_t))
    drift = np.linalg.norm(recordings["noisy"].state[:m, :3] - recordings["clean"].state[:m, :3], axis=-1)
    assert drift.max() > 0.01
    with h5py.File(tmp_path / "noisy.h5") as f:
        assert json.loads(f.attrs["extra_json"])["dart_noise_m"] == 0.02
