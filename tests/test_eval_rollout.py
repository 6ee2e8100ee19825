"""Closed-loop evaluation on the C MuJoCo engine: the scripted ceiling, the hold-still floor,
determinism, the chunk broker's query schedule inside the loop, what a trained policy is shown,
and videos. Every rollout here uses the same task and batch size, so the environment's compiled
step is shared (compiling it is most of this module's time)."""

import os

import cv2
import numpy as np
import pytest

from vla_jax.control.chunking import ChunkingConfig
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.policies import HoldStillPolicy, ScriptedPolicy, TrainedPolicy
from vla_jax.eval.rollout import evaluate
from vla_jax.inference.policy import PolicySpec
from vla_jax.sim.tasks import FAILURES, NEVER_GRASPED

TASK, WORLDS = "pick", 8
CPU = RolloutConfig(engine="mujoco")


@pytest.fixture(scope="module")
def scripted():
    return evaluate(ScriptedPolicy(), TASK, WORLDS, ("A",), seed=0, config=CPU)


def test_scripted_teleoperator_is_the_ceiling(scripted):
    summary = scripted.summaries()["all"]
    assert summary.episodes == WORLDS
    assert summary.success_rate >= 0.95, {FAILURES[f]: int((scripted.outcomes.failure == f).sum()) for f in set(scripted.outcomes.failure)}
    # a success ends the episode at the lift, well inside the 9 s limit
    assert np.all(scripted.outcomes.end_time[scripted.outcomes.success] < 9.0)
    assert scripted.timing["world_steps"] == scripted.timing["control_steps"] * WORLDS


def test_hold_still_never_succeeds():
    result = evaluate(HoldStillPolicy(), TASK, WORLDS, ("A",), seed=0, config=CPU)
    assert result.summaries()["all"].success_rate == 0.0
    np.testing.assert_array_equal(result.outcomes.failure, NEVER_GRASPED)  # never lifted by the 9 s limit
    np.testing.assert_allclose(result.outcomes.end_time, 9.0, atol=1e-6)


def test_same_seed_same_results_and_another_seed_differs(scripted):
    again = evaluate(ScriptedPolicy(), TASK, WORLDS, ("A",), seed=0, config=CPU)
    for field in ("success", "failure", "end_time"):
        np.testing.assert_array_equal(getattr(again.outcomes, field), getattr(scripted.outcomes, field))
    other = evaluate(ScriptedPolicy(), TASK, WORLDS, ("A",), seed=1, config=CPU)
    assert not np.array_equal(other.outcomes.end_time, scripted.outcomes.end_time)


class _Recording:
    """A stand-in for a served model: records what it is shown, answers with hold-still chunks."""

    def __init__(self, cameras=("front", "top"), chunk=4, history=2):
        self.spec = PolicySpec(cameras=cameras, image_size=32, proprio_history=history, action_chunk=chunk,
                               action_dim=23, prompts=("pick up the cube the person is pointing at",),
                               model_size="fake", n_params=0)
        self.seen = []

    def preprocess(self, observations):
        self.seen.append(observations)
        return observations

    def model(self, inputs):
        return inputs

    def decode(self, outputs, observations):
        return np.repeat(observations["proprio"][:, -1:], self.spec.action_chunk, axis=1)


@pytest.mark.parametrize("chunking, query_steps", [
    (ChunkingConfig(mode="open_loop"), [0, 4]),  # the whole chunk of 4, then the next
    (ChunkingConfig(mode="open_loop", execute_steps=1), [0, 1, 2, 3, 4, 5]),
    (ChunkingConfig(mode="ensemble", query_every=2), [0, 2, 4]),
])
def test_policy_is_queried_on_the_broker_schedule_with_training_style_observations(chunking, query_steps):
    staged = _Recording()
    config = RolloutConfig(engine="mujoco", chunking=chunking, max_steps=6, render_size=48)
    result = evaluate(TrainedPolicy(staged), TASK, WORLDS, ("A",), seed=0, config=config)
    times = [float(np.asarray(o["sim"].obs["time"])[0]) for o in staged.seen]
    np.testing.assert_allclose(times, np.array(query_steps) * 0.1, atol=1e-6)
    first, last = staged.seen[0], staged.seen[-1]
    assert sorted(first["images"]) == ["front", "top"]
    assert first["images"]["front"].shape == (WORLDS, 48, 48, 3) and first["images"]["front"].dtype == np.uint8
    assert not np.array_equal(first["images"]["front"], first["images"]["top"])
    assert first["prompt"] == ["pick up the cube the person is pointing at"] * WORLDS
    # proprio history, oldest first: the episode's first frame repeated, then real history
    np.testing.assert_array_equal(first["proprio"][:, 0], first["proprio"][:, 1])
    np.testing.assert_allclose(last["proprio"][:, -1], np.asarray(last["sim"].obs["proprio"]), atol=1e-6)
    # cut off by max_steps before anything could happen: every world counts as timed out
    assert result.summaries()["all"].failures["timed_out"] == WORLDS


def test_videos_of_the_first_worlds_are_written(tmp_path):
    config = RolloutConfig(engine="mujoco", max_steps=3, videos=2, video_dir=str(tmp_path), render_size=32)
    result = evaluate(HoldStillPolicy(), TASK, WORLDS, ("A",), seed=0, config=config)
    assert [os.path.basename(v) for v in result.videos] == [f"hold_still_pick_A_world{w}_timed_out.mp4" for w in (0, 1)]
    capture = cv2.VideoCapture(result.videos[0])
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    assert int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)) == 64  # 2 x 2 tiles of 32 px
    capture.release()
    assert result.timing["render_s"] > 0
