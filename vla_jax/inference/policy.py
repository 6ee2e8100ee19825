"""The interface the model host serves: a policy split into timed stages.

The Policy contract (docs/ARCHITECTURE.md) is ``policy(observations) -> float32 [W, K, 23]``
decoded raw chunks. The server reports where the time goes, so a served policy exposes the
three stages the contract composes:

    preprocess(observations) -> inputs     images/proprio/prompt -> model batch (shared transforms)
    model(inputs) -> outputs               the network, finished (a JAX policy blocks until ready)
    decode(outputs, observations) -> [W, K, 23] float32 raw actions (action codec + statistics)

``observations`` is the validated map of ``protocol.validate_observation``:
``{"images": {camera: uint8 [W, R, R, 3]}, "proprio": float32 [W, H, 23], "prompt": [W] str}``.

numpy only here; the trained policy (JAX) lives in ``checkpoint_policy.py``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0], np.float32)


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What a served policy expects and returns; sent as the metadata message.

    image_size is the model's input resolution R: images of any size are resized to R x R by the
    training transform on the server.
    """

    cameras: tuple[str, ...]
    image_size: int
    proprio_history: int
    action_chunk: int
    action_dim: int
    prompts: tuple[str, ...]
    model_size: str
    n_params: int

    def to_message(self) -> dict:
        return {**dataclasses.asdict(self), "cameras": list(self.cameras), "prompts": list(self.prompts)}


class ObservationError(ValueError):
    """An observation the policy cannot take (valid on the wire, e.g. a prompt too long in tokens)."""


class StagedPolicy(Protocol):
    spec: PolicySpec

    def preprocess(self, observations: dict) -> Any: ...

    def model(self, inputs: Any) -> Any: ...

    def decode(self, outputs: Any, observations: dict) -> np.ndarray: ...


def run_policy(policy: StagedPolicy, observations: dict) -> np.ndarray:
    """The Policy contract over a staged policy: decoded raw chunks float32 [W, K, A]."""
    return policy.decode(policy.model(policy.preprocess(observations)), observations)


def warmup_observation(spec: PolicySpec, n_worlds: int = 1) -> dict:
    """A valid observation of the spec's shapes (black images, the origin pose with the identity
    rotation), used to compile and warm up a policy before the server accepts connections."""
    proprio = np.zeros((n_worlds, spec.proprio_history, spec.action_dim), np.float32)
    proprio[..., 3:7] = IDENTITY_QUAT
    images = {c: np.zeros((n_worlds, spec.image_size, spec.image_size, 3), np.uint8) for c in spec.cameras}
    return {"images": images, "proprio": proprio, "prompt": [spec.prompts[0]] * n_worlds}
