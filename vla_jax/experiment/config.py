"""The config of one training run, composed of the component configs.

`RunConfig` is what `--set a.b=value` addresses: `data.*` (which dataset, generated and cached
when missing, and how the loader reads it; images are read at the model's resolution), `actions.*` (the action space), `loss.*`, `model.*`
(the model's own config type), `train.*` (the trainer) and `eval.*`. Every section is a frozen
dataclass; the named arms and size presets in `configs/` are override dicts on top of it.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from vla_jax.eval.config import ClosedLoopConfig
from vla_jax.models.vla import VLAConfig
from vla_jax.train.config import TrainConfig

CAMERAS = ("hand_left", "hand_right", "front", "top")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The simulator dataset a run trains on (generated into `root` if missing) and the loader."""

    root: str = "data"
    task: str = "pick"  # a simulator task, or several joined by "+" ("pick+pass")
    collaborators: tuple[str, ...] = ("A",)  # the training (and validation) collaborators
    episodes: int = 40  # simulated episodes per training collaborator
    val_fraction: float = 0.2
    seed: int = 0  # simulation and split seed: part of the dataset's identity
    # Collaborators recorded only for evaluation (trainer_overfitting: train on A, test on B).
    heldout_collaborators: tuple[str, ...] = ()
    heldout_episodes: int = 8
    sim_image_size: int = 128  # the simulator renders at this size; the loader resizes to the model's
    cameras: tuple[str, ...] = CAMERAS
    history: int = 2
    chunk: int = 16
    max_prompt_len: int = 48  # byte-level tokens: the simulator prompts are ~45 characters
    workers: int = 2  # simulator processes and loader threads


@dataclasses.dataclass(frozen=True)
class ActionSpaceConfig:
    """The paper's action post-processing: "compact" (delta pos, rotvec, PCA) or "identity" (raw 23-D)."""

    kind: Literal["compact", "identity"] = "compact"
    n_components: int = 4
    normalization: Literal["bounds", "gaussian"] = "bounds"


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Composite loss = action loss + aux_weight * hand-pose auxiliary loss."""

    # "l1": L1 on every action dim. "directional" / "directional_literal": the directional loss
    # (corrected form / the paper's printed form) on the delta-position and rotation-vector
    # triples of the compact action, L1 on the PCA dims.
    action: Literal["l1", "directional", "directional_literal"] = "l1"
    directional_r: float = 0.1
    aux_weight: float = 1.0  # 0 disables the hand head (the "-aux" arm)
    target_loss: Literal["l2", "ce"] = "l2"  # the target-cube term: L2 on softmax (paper) or cross-entropy


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Offline evaluation on the validation trajectories, and closed-loop evaluation in simulated
    worlds after training (`closed_loop.n_worlds` 0: off; empty tasks/collaborators: the run's
    own task, and its training plus held-out collaborators; rendered at data.sim_image_size)."""

    max_frames: int = 4096  # frames of each evaluation split scored (all, when fewer)
    batch_size: int = 64
    closed_loop: ClosedLoopConfig = ClosedLoopConfig(n_worlds=0)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    experiment: str
    arm: str
    seed: int
    size: Literal["tiny", "small", "paper"]
    data: DataConfig
    actions: ActionSpaceConfig
    loss: LossConfig
    # The model's own config type (vla_jax.models.vla.VLAConfig), set whole by the size preset.
    # Its chunk, proprio_history, action_dim and image size follow data.chunk, data.history and
    # the action space (see `vla_jax.experiment.spec.finalize`), so they are set there.
    model: VLAConfig
    train: TrainConfig
    eval: EvalConfig
