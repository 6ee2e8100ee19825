"""A deterministic numpy policy and observations shared by the server tests (ours and openpi's client)."""

import threading
import time

import numpy as np

from vla_jax.control import planner
from vla_jax.inference.policy import ObservationError, PolicySpec, run_policy
from vla_jax.rig import CAMERAS
from vla_jax.serve.server import ServerLimits

R, H, K, A = 8, 2, 4, 23
# Set while a "sleep:S" request is inside the model: tests that need requests to arrive during a
# slow call wait for it instead of guessing how long the slow one takes to get there.
MODEL_SLEEPING = threading.Event()


class EchoPolicy:
    """actions[w, k] = proprio[w, -1] + (k + 1) * mean(front image) / 255 + 0.001 * len(prompt).

    Prompt "raise" makes the model raise; "sleep:S" makes it take S seconds; "untokenizable" is
    rejected by preprocessing as invalid input.
    """

    spec = PolicySpec(
        cameras=CAMERAS, image_size=R, proprio_history=H, action_chunk=K, action_dim=A,
        prompts=(planner.PICK_PROMPT, planner.PASS_PROMPT), model_size="echo", n_params=0,
    )

    def preprocess(self, observations):
        if "untokenizable" in observations["prompt"]:
            raise ObservationError("prompt has 99 tokens; the model takes at most 32")
        brightness = observations["images"]["front"].reshape(len(observations["prompt"]), -1).mean(-1) / 255.0
        return observations["proprio"][:, -1], brightness, observations["prompt"]

    def model(self, inputs):
        last, brightness, prompts = inputs
        for prompt in prompts:
            if prompt == "raise":
                raise ValueError("the model refuses this prompt")
            if prompt.startswith("sleep:"):
                MODEL_SLEEPING.set()
                time.sleep(float(prompt.split(":")[1]))
                MODEL_SLEEPING.clear()
        steps = np.arange(1, K + 1)[None, :, None]
        lengths = np.array([len(p) for p in prompts])[:, None, None]
        return last[:, None, :] + steps * brightness[:, None, None] + 0.001 * lengths

    def decode(self, outputs, observations):
        return outputs.astype(np.float32)


LIMITS = ServerLimits(max_message_bytes=2**20, max_prompt_chars=64, max_clients=4, max_worlds=3,
                      idle_timeout_s=5.0, inference_timeout_s=1.0, open_timeout_s=2.0)


def observation(n_worlds=1, seed=0, prompt=planner.PICK_PROMPT, size=R):
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (n_worlds, size, size + 1, 3), dtype=np.uint8) for c in CAMERAS}
    proprio = rng.normal(size=(n_worlds, H, A)).astype(np.float32)
    return {"images": images, "proprio": proprio, "prompt": prompt}


def expected_actions(obs):
    prompts = [obs["prompt"]] * obs["proprio"].shape[0] if isinstance(obs["prompt"], str) else obs["prompt"]
    return run_policy(EchoPolicy(), {**obs, "prompt": prompts})
