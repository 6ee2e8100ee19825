"""The simulator-as-robot demo loop through the socket, with a hold-still policy (no training)."""

import cv2
import numpy as np
import pytest

from vla_jax.control.chunking import ChunkingConfig
from vla_jax.control.planner import PASS_PROMPT, PICK_PROMPT, PlannerConfig
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.demo import DemoConfig, run_demo
from vla_jax.eval.video import CAPTION_PX
from vla_jax.inference.policy import PolicySpec
from vla_jax.rig import CAMERAS

K = 4


class HoldStill:
    """Commands the current measured state for every chunk step."""

    spec = PolicySpec(cameras=CAMERAS, image_size=32, proprio_history=2, action_chunk=K, action_dim=23,
                               prompts=(PICK_PROMPT, PASS_PROMPT), model_size="hold_still", n_params=0)

    def preprocess(self, observations):
        return observations["proprio"][:, -1]

    def model(self, state):
        return np.repeat(state[:, None], K, axis=1)

    def decode(self, outputs, observations):
        return outputs.astype(np.float32)


@pytest.mark.slow  # builds and compiles the simulated rig (~25 s of CPU)
def test_demo_runs_the_episode_through_the_socket_and_writes_the_video(tmp_path):
    video = str(tmp_path / "demo.mp4")
    config = DemoConfig(max_steps=6, camera_size=48, chunking=ChunkingConfig(execute_steps=3))
    summary = run_demo(HoldStill(), config, video)
    assert summary["steps"] == 6 and summary["policy_queries"] == 2  # chunks at steps 0 and 3
    assert summary["pass_prompt_from_step"] == -1  # the hand never grasped, so no switch
    assert not summary["success"]
    capture = cv2.VideoCapture(video)
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    ok, frame = capture.read()
    assert ok and frame.shape[:2] == (2 * 48 + CAPTION_PX, 2 * 48)


def test_the_demo_plays_a_run_as_its_closed_loop_evaluation_did():
    chunking, planner = ChunkingConfig(mode="ensemble", query_every=2), PlannerConfig(lift_height=0.2)
    rollout = RolloutConfig(chunking=chunking, planner=planner, render_size=64, grasp_distance=0.04, max_steps=9)
    config = DemoConfig.from_rollout(rollout)
    assert (config.chunking, config.planner, config.camera_size, config.grasp_distance) == (chunking, planner, 64, 0.04)
    assert (config.task, config.max_steps) == (DemoConfig.task, DemoConfig.max_steps)  # the demo's own episode
