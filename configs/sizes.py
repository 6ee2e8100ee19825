"""`--size tiny|small|paper`: the model size and the run length and data volume that suit it.

tiny: every test; seconds on a CPU. small: the default CPU experiments, sized for
`experiments/run.py --exp ablation_film` (data generation, two arms, evaluation: about 16 min on
two cores, README.md) to beat the trivial baselines on every error: 1600 steps of batch 16 (~6
epochs of the 80-episode dataset) take the position, hand-joint and compact-space errors to 27-49 %
of the better baseline's and the end-effector rotation to 72-74 %. The rotation is the slow one:
the wrist's yaw turn to the cube is not resolved by 32-px images, but its rest follows from the
proprio history's motion, which the model reads once the increments are standardised
(`vla_jax.actions.proprio`); at 800 steps it stayed at 93 %, at 99 % with raw increments. 80
rather than 40 episodes took the rotation from 112 % to 98 % (raw increments) and every other
error down by 1-2 points, for ~2 more minutes of simulation.
paper: the paper's hyperparameters at the 7B size, for a multi-GPU machine.
"""

from vla_jax.config.registry import Registry
from vla_jax.experiment.spec import SizePreset

SIZES: Registry[SizePreset] = Registry("size")

SIZES.register("tiny", SizePreset("tiny", "tests: tiny model, a handful of steps", "tiny", {
    "data.episodes": 4,
    "data.sim_image_size": 32,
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

SMALL = {
    "data.episodes": 80,
    "data.sim_image_size": 64,
    "data.heldout_episodes": 10,
    "data.chunk": 16,
    # A hand camera sees the cubes up close (reach, grasp, yaw); the front camera sees the
    # collaborator's gesture.
    "data.cameras": ("hand_left", "front"),
    "train.steps": 1600,
    "train.batch_size": 16,
    "train.log_every": 10,
    "train.eval_every": 0,
    "train.checkpoint_every": 400,
    "train.optimizer.schedule": "cosine",
    "train.optimizer.warmup_steps": 30,
    "train.optimizer.lr": 1e-3,
    "train.train_base": True,
    "train.frozen_dtype": "float32",
    "model.lora.rank": 0,  # trained from scratch: adapters on random weights would be pointless
    "eval.max_frames": 1024,
    # Closed loop: 16 worlds per (task, collaborator) at the recording size, each arm's rollout
    # under a minute here. Chunks temporally ensembled (a query every control step): the `full` arm
    # of this preset's ablation_film picks in 14/32 worlds so, 3/32 playing whole chunks open loop
    # (docs/EVALUATION.md, "Chunking at the small size").
    "eval.closed_loop.n_worlds": 16,
    "eval.closed_loop.rollout.chunking.mode": "ensemble",
}
SIZES.register("small", SizePreset("small", "default CPU experiments: from scratch, ~minutes per arm", "small", SMALL))

# study: the small model trained for closed-loop success rather than for the main job's time limit
# (docs/EVALUATION.md, "What the recipe is made of"), evaluated on 64 worlds per task and
# collaborator, every 400-step checkpoint kept for the learning curve.
SIZES.register("study", SizePreset("study", "the small model's closed-loop recipe: longer training, 64 worlds", "small", {
    **SMALL,
    "train.steps": 4000,
    "train.keep_checkpoints": 10,
    "eval.closed_loop.n_worlds": 64,
}))

# The paper: batch 6 per GPU x 4 H100 = 24, 20 epochs, lr 3e-4, LoRA 32, chunk 16, proprio
# history 2, head 1024, bf16 base, four cameras at 224 px.
SIZES.register("paper", SizePreset("paper", "the paper's recipe at 7B (GPU)", "paper", {
    "data.episodes": 100,
    "data.sim_image_size": 224,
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
    # Measured at batch 6 on one H100/H200 (docs/PERFORMANCE.md, "Levers"): scanned LLM layers with
    # full rematerialisation fit 4 images in an 80 GB card (44.1 GiB on an H100); the lighter
    # "dots_with_no_batch_dims_saveable" is 1.11-1.13x faster but takes 71.7 GiB at 4 images and
    # 53.3 at 2, so full remat stays for the headroom. cuDNN's flash attention in the LLM; XLA's in
    # the ViTs, whose 261-token sequences cuDNN's flash backward rejects.
    # Inference unrolls the layers again (vla_jax.inference.predict).
    "model.llm.scan_layers": True,
    "model.llm.remat_policy": "nothing_saveable",
    "model.llm.attention": "cudnn",
    "model.siglip.attention": "xla",
    "model.dino.attention": "xla",
}))
