"""Typed configs of the trainer: the optimizer, its schedule and the training loop."""

from __future__ import annotations

import dataclasses
from typing import Literal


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
        if self.steps < 1:
            raise ValueError(f"train.steps must be >= 1, got {self.steps}")
        if self.batch_size < 1 or self.accum_steps < 1:
            raise ValueError("train.batch_size and train.accum_steps must be >= 1")
        if self.batch_size % self.accum_steps:
            raise ValueError(
                f"train.batch_size={self.batch_size} must be a multiple of "
                f"train.accum_steps={self.accum_steps}"
            )
