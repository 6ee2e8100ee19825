"""The simulator dataset a run needs, generated on first use and cached under `data/`.

A dataset's folder name is its identity (task, collaborators, episodes, seed), so every
experiment that asks for the same data reuses it and a different request never overwrites it:

    data/sim-<task>-<collaborators>-<episodes>ep-s<seed>/
        raw/<collaborator>/*.h5    raw HDF5 recordings (vla_jax.sim.generate)
        dataset/                   post-processed trajectories, tfds/, stats.json (vla_jax.data)

The folder appears under its final name only when complete (built under a temporary name and
renamed), so an interrupted generation is redone rather than half-used.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from vla_jax.data.build import build_dataset
from vla_jax.data.postprocess import postprocess
from vla_jax.data.stats import STATS_FILE
from vla_jax.experiment.config import DataConfig


def dataset_name(task: str, collaborators: tuple[str, ...], episodes: int, seed: int) -> str:
    return f"sim-{task}-{''.join(collaborators)}-{episodes}ep-s{seed}"


def ensure_dataset(
    root: str | os.PathLike, task: str, collaborators: tuple[str, ...], episodes: int, seed: int,
    val_fraction: float, chunk: int,
) -> Path:
    """The dataset folder (holding tfds/ and stats.json), generating it if it is not cached."""
    root = Path(root).absolute()
    final = root / dataset_name(task, collaborators, episodes, seed)
    dataset_dir = final / "dataset"
    if (dataset_dir / STATS_FILE).exists():
        return dataset_dir
    if final.exists():
        raise FileExistsError(
            f"{final}: exists but holds no {STATS_FILE}; it is not a finished dataset (remove it "
            "to regenerate)"
        )
    # Imported here: a cached dataset needs no simulator (nor MuJoCo).
    from vla_jax.sim.generate import main as generate_main

    root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=root, prefix=f".{final.name}.tmp-"))
    try:
        for index, collaborator in enumerate(collaborators):
            argv = ["--task", task, "--episodes", str(episodes), "--collaborator", collaborator,
                    "--seed", str(seed * 1000 + index), "--out", str(work / "raw" / collaborator)]
            if generate_main(argv) != 0:
                raise RuntimeError(f"simulator generation failed: python -m vla_jax.sim.generate {' '.join(argv)}")
        processed = work / "dataset"
        for collaborator in collaborators:
            postprocess(work / "raw" / collaborator, processed, on_error="fail")
        build_dataset(processed, processed, val_fraction=val_fraction, seed=seed, chunk=chunk)
        os.replace(work, final)
    finally:
        if work.exists():
            shutil.rmtree(work)
    return dataset_dir


def training_dataset(data: DataConfig) -> Path:
    return ensure_dataset(data.root, data.task, data.collaborators, data.episodes, data.seed,
                          data.val_fraction, data.chunk)


def heldout_datasets(data: DataConfig) -> dict[str, Path]:
    """{collaborator: dataset folder} of the evaluation-only collaborators (all their episodes unseen)."""
    return {
        c: ensure_dataset(data.root, data.task, (c,), data.heldout_episodes, data.seed + 1,
                          data.val_fraction, data.chunk)
        for c in data.heldout_collaborators
    }
