"""Tiny cached datasets for the experiment tests, built from the data pipeline's synthetic recordings.

They are written under the very folder names `vla_jax.experiment.datasets` looks up, so an
experiment run with `--set data.root=<root>` finds them cached and never starts the simulator
(which has its own tests); everything downstream of the raw recordings is the real pipeline.
"""

from __future__ import annotations

from pathlib import Path

from configs.sizes import SIZES
from vla_jax.data.build import build_dataset
from vla_jax.data.postprocess import postprocess
from vla_jax.data.synthetic import write_synthetic_recording
from vla_jax.experiment.config import DataConfig
from vla_jax.experiment.datasets import PROCESSED, build_name, dataset_name

TINY = SIZES.get("tiny").overrides


def write_tiny_dataset(root: Path, collaborators: str, episodes: int, seed: int, task: str = "pick") -> Path:
    """`episodes` per collaborator (one letter each); `task` may join several with "+" (as
    `data.task` does): episodes take the tasks in turn."""
    final = root / dataset_name(task, tuple(collaborators), episodes, seed, TINY.get("data.sim_image_size", 128))
    names = task.split("+")
    for collaborator in collaborators:
        raw = final / "raw" / collaborator
        for i in range(episodes):
            write_synthetic_recording(raw / f"{collaborator}{i}.h5", seed=seed * 100 + i, duration_s=1.6 + 0.2 * i,
                                      image_size=24, task=names[i % len(names)], target_cube=i % 2,
                                      collaborator=collaborator)
    postprocess([final / "raw" / c for c in collaborators], final / PROCESSED)
    built = final / build_name(DataConfig.val_fraction, TINY["data.chunk"])
    build_dataset(final / PROCESSED, built, val_fraction=DataConfig.val_fraction, seed=seed, chunk=TINY["data.chunk"])
    return built


def tiny_data_root(root: Path) -> Path:
    """The training sets of the tiny size (collaborator A; A and B), the held-out collaborators B
    and C, and the pick + pass training set of the experiments where the prompt varies."""
    write_tiny_dataset(root, "A", TINY["data.episodes"], 0)
    write_tiny_dataset(root, "AB", TINY["data.episodes"], 0)
    for heldout in "BC":
        write_tiny_dataset(root, heldout, TINY["data.heldout_episodes"], 1)
    write_tiny_dataset(root, "A", TINY["data.episodes"], 0, task="pick+pass")
    return root
