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
from vla_jax.experiment.datasets import dataset_name

TINY = SIZES.get("tiny").overrides


def write_tiny_dataset(root: Path, collaborator: str, episodes: int, seed: int, task: str = "pick") -> Path:
    """`task` may join several with "+" (as `data.task` does): episodes take the tasks in turn."""
    final = root / dataset_name(task, (collaborator,), episodes, seed, TINY.get("data.sim_image_size", 128))
    raw = final / "raw" / collaborator
    names = task.split("+")
    for i in range(episodes):
        write_synthetic_recording(raw / f"{collaborator}{i}.h5", seed=seed * 100 + i, duration_s=1.6 + 0.2 * i,
                                  image_size=24, task=names[i % len(names)], target_cube=i % 2, collaborator=collaborator)
    postprocess(raw, final / "dataset")
    build_dataset(final / "dataset", val_fraction=0.25, seed=seed, chunk=TINY["data.chunk"])
    return final / "dataset"


def tiny_data_root(root: Path) -> Path:
    """The training set of the tiny size (collaborator A), the held-out collaborator B, and the
    pick + pass training set of the long-horizon experiment."""
    write_tiny_dataset(root, "A", TINY["data.episodes"], 0)
    write_tiny_dataset(root, "B", TINY["data.heldout_episodes"], 1)
    write_tiny_dataset(root, "A", TINY["data.episodes"], 0, task="pick+pass")
    return root
