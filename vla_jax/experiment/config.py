"""The config of one training run, composed of the component configs.

`RunConfig` is what `--set a.b=value` addresses: `data.*` (which dataset, generated and cached
when missing, and how the loader reads it; images are read at the model's resolution), `actions.*` (the action space), `loss.*`, `model.*`
(the model's own config type), `train.*` (the trainer) and `eval.*`. Every section is a frozen
dataclass; the named arms and size presets in `configs/` are override dicts on top of it.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from vla_jax.actions.codec import ActionSpaceConfig
from vla_jax.config.overrides import require
from vla_jax.data.tokenizer import MAX_PROMPT_LEN
from vla_jax.eval.config import EvalConfig
from vla_jax.models.vla import VLAConfig
from vla_jax.rig import CAMERAS
from vla_jax.train.config import TrainConfig
from vla_jax.train.objective import LossConfig


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The simulator dataset a run trains on (generated into `root` if missing) and the loader."""

    root: str = "data"
    # A dataset folder to train on instead of the simulator's (one built by vla_jax.data.build or
    # imported by vla_jax.data.lerobot); task, collaborators, episodes and seed then describe nothing.
    dataset: str = ""
    task: str = "pick"  # a simulator task, or several joined by "+" ("pick+pass")
    collaborators: tuple[str, ...] = ("A",)  # the training (and validation) collaborators
    episodes: int = 40  # simulated episodes per training collaborator
    val_fraction: float = 0.2
    seed: int = 0  # simulation and split seed: part of the dataset's identity
    # DART: std (metres) of the noise on the teleoperator's executed tool position while it
    # records (labels stay its clean commands; vla_jax.sim.generate); part of the dataset's identity.
    dart_noise: float = 0.0
    # Collaborators recorded only for evaluation (trainer_overfitting: train on A, test on B).
    heldout_collaborators: tuple[str, ...] = ()
    heldout_episodes: int = 8
    sim_image_size: int = 128  # the simulator renders at this size; the loader resizes to the model's
    # The resolution the model reads (both ViTs, a multiple of their patch); 0: the size preset's.
    image_size: int = 0
    cameras: tuple[str, ...] = CAMERAS
    history: int = 2
    chunk: int = 16
    max_prompt_len: int = MAX_PROMPT_LEN
    # The prompt's wording (vla_jax.data.prompts): the recorded tacit one (the target shown by
    # gesture only) or an explicit one naming the cube, applied by the loader.
    prompt: Literal["tacit", "explicit"] = "tacit"
    workers: int = 2  # simulator processes and loader threads
    # Follow model.weights (set by `vla_jax.experiment.spec.finalize`, not by hand): the prompt and
    # image preprocessing (`vla_jax.data.transforms.processor_transform`), "openvla" when the
    # converted directory has a LLaMA tokenizer.model, and that file's SHA-256, which serving checks.
    processor: Literal["bytes", "openvla"] = "bytes"
    tokenizer_sha256: str = ""

    def __post_init__(self):
        require(self, "root", bool(self.root.strip()), "a folder path")
        require(self, "task", all(self.task.split("+")), "a task name, or several joined by '+'")
        for name in ("collaborators", "cameras"):
            values = getattr(self, name)
            require(self, name, bool(values) and len(set(values)) == len(values), "distinct names, at least one")
        require(self, "cameras", set(self.cameras) <= set(CAMERAS), f"names from {CAMERAS}")
        require(self, "heldout_collaborators", not set(self.heldout_collaborators) & set(self.collaborators),
                "collaborators not also trained on")
        require(self, "val_fraction", 0 < self.val_fraction < 1, "a number in (0, 1)")
        require(self, "seed", self.seed >= 0, "an integer >= 0")
        for name in ("episodes", "heldout_episodes", "history", "chunk", "max_prompt_len", "workers"):
            require(self, name, getattr(self, name) >= 1, "an integer >= 1")
        require(self, "sim_image_size", self.sim_image_size >= 8, "an integer >= 8 (pixels)")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    experiment: str
    arm: str
    seed: int
    size: Literal["tiny", "small", "study", "paper"]
    data: DataConfig
    actions: ActionSpaceConfig
    loss: LossConfig
    # The model's own config type (vla_jax.models.vla.VLAConfig), set whole by the size preset.
    # Its chunk, proprio_history, action_dim and image size follow data.chunk, data.history and
    # the action space (see `vla_jax.experiment.spec.finalize`), so they are set there.
    model: VLAConfig
    train: TrainConfig
    eval: EvalConfig

    def __post_init__(self):
        require(self, "seed", self.seed >= 0, "an integer >= 0")
