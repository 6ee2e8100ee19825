"""Typed configs of the trainer: the optimizer, its schedule and the training loop."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from vla_jax.config.overrides import require


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW with an optional warmup and decay; the paper trains with Adam at 3e-4.

    `weight_decay = 0` (the default) makes AdamW exactly the paper's Adam.
    """

    lr: float = 3e-4
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.0
    # "constant": lr throughout (after warmup); "cosine" / "linear": decay to lr * end_lr_fraction.
    schedule: Literal["constant", "cosine", "linear"] = "constant"
    warmup_steps: int = 0
    end_lr_fraction: float = 0.0
    clip_norm: float | None = 1.0

    def __post_init__(self):
        require(self, "lr", math.isfinite(self.lr) and self.lr > 0, "a finite number > 0")
        for name in ("b1", "b2"):
            require(self, name, 0 <= getattr(self, name) < 1, "a number in [0, 1)")
        require(self, "eps", math.isfinite(self.eps) and self.eps > 0, "a finite number > 0")
        require(self, "weight_decay", math.isfinite(self.weight_decay) and self.weight_decay >= 0,
                "a finite number >= 0")
        require(self, "warmup_steps", self.warmup_steps >= 0, "an integer >= 0")
        require(self, "end_lr_fraction", 0 <= self.end_lr_fraction <= 1, "a number in [0, 1]")
        require(self, "clip_norm", self.clip_norm is None or (math.isfinite(self.clip_norm) and self.clip_norm > 0),
                "None (no clipping) or a finite number > 0")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The loop: how long, how big, how often to log, evaluate and checkpoint."""

    steps: int = 1000
    # When > 0, the run length in passes over the training frames; the task turns it into
    # `steps` once the dataset size is known (the paper trains 20 epochs).
    epochs: int = 0
    # Global batch per optimizer step, summed over devices (and hosts) and micro-batches.
    batch_size: int = 24
    # Micro-batches per step: each device runs `accum_steps` forward/backward passes of
    # batch_size / (devices * accum_steps) examples and averages their gradients.
    accum_steps: int = 1
    optimizer: OptimizerConfig = OptimizerConfig()
    log_every: int = 10
    eval_every: int = 0  # 0: evaluate only at the end
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    # The paper casts the whole network to bfloat16; weights outside the trainable mask stay
    # bf16, trainable ones (and the optimizer state) are float32 masters.
    frozen_dtype: Literal["bfloat16", "float32"] = "bfloat16"
    # False: only the model's trainable mask (LoRA, FiLM, new modules) learns, the paper's
    # fine-tuning recipe. True: every weight learns, for models trained from scratch (our CPU
    # experiments, where no pretrained weights exist).
    train_base: bool = False

    def __post_init__(self):
        for name in ("steps", "batch_size", "accum_steps", "log_every", "keep_checkpoints"):
            require(self, name, getattr(self, name) >= 1, "an integer >= 1")
        for name in ("epochs", "eval_every", "checkpoint_every"):
            require(self, name, getattr(self, name) >= 0, "an integer >= 0 (0: off)")
        # batch_size % accum_steps is checked once the whole run config is resolved
        # (`vla_jax.experiment.spec.validate`): overrides set one field at a time.
