"""`--size tiny|small|paper`: the model size and the run length and data volume that suit it.

tiny: every test; seconds on a CPU. small: the default CPU experiments, sized so
`experiments/run.py --exp ablation_film` (data generation, two arms, evaluation) fits 20
minutes on two cores and still learns well past the trivial baselines. paper: the paper's
hyperparameters at the 7B size, for a multi-GPU machine.
"""

from vla_jax.config.registry import Registry
from vla_jax.experiment.spec import SizePreset

SIZES: Registry[SizePreset] = Registry("size")

SIZES.register("tiny", SizePreset("tiny", "tests: tiny model, a handful of steps", "tiny", {
    "data.episodes": 4,
    "data.heldout_episodes": 2,
    "data.chunk": 4,
    "data.cameras": ("front",),
    "data.workers": 1,
    "train.steps": 2,
    "train.batch_size": 4,
    "train.log_every": 1,
    "train.checkpoint_every": 2,
    "train.train_base": True,
    "train.frozen_dtype": "float32",
    "model.lora.rank": 0,
    "eval.max_frames": 16,
    "eval.batch_size": 8,
}))

SIZES.register("small", SizePreset("small", "default CPU experiments: from scratch, ~minutes per arm", "small", {
    "data.episodes": 40,
    "data.heldout_episodes": 10,
    "data.chunk": 16,
    "data.cameras": ("front", "top"),
    "train.steps": 600,
    "train.batch_size": 16,
    "train.log_every": 10,
    "train.eval_every": 0,
    "train.checkpoint_every": 300,
    "train.optimizer.schedule": "cosine",
    "train.optimizer.warmup_steps": 30,
    "train.optimizer.lr": 1e-3,
    "train.train_base": True,
    "train.frozen_dtype": "float32",
    "model.lora.rank": 0,  # trained from scratch: adapters on random weights would be pointless
    "eval.max_frames": 1024,
}))

# The paper: batch 6 per GPU x 4 H100 = 24, 20 epochs, lr 3e-4, LoRA 32, chunk 16, proprio
# history 2, head 1024, bf16 base, four cameras at 224 px.
SIZES.register("paper", SizePreset("paper", "the paper's recipe at 7B (GPU)", "paper", {
    "data.episodes": 100,
    "data.chunk": 16,
    "data.history": 2,
    "data.workers": 8,
    "train.batch_size": 24,
    "train.epochs": 20,
    "train.optimizer.lr": 3e-4,
    "train.log_every": 10,
    "train.checkpoint_every": 1000,
    "train.train_base": False,
    "train.frozen_dtype": "bfloat16",
    "model.lora.rank": 32,
    "model.head_hidden": 1024,
}))
