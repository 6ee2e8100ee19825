"""The simulator dataset a run needs, generated on first use and cached under `data/`.

A dataset's folder name is its identity (recording version, task, collaborators, episodes, seed,
image size), so every experiment that asks for the same data reuses it and a different request
never overwrites it:

    data/sim-v<version>-<task>-<collaborators>-<episodes>ep-s<seed>-<image size>px/
        raw/<task>/<collaborator>/*.h5  raw HDF5 recordings (vla_jax.sim.generate)
        dataset/                   post-processed trajectories, tfds/, stats.json (vla_jax.data)

The folder appears under its final name only when complete (built under a temporary name and
renamed), so an interrupted generation is redone rather than half-used.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from vla_jax.data.build import build_dataset, refresh_stats
from vla_jax.data.postprocess import postprocess
from vla_jax.data.stats import STATS_FILE, stats_are_current
from vla_jax.experiment.config import DataConfig


# What the simulator and its scripted teleoperator record. Bumped whenever they change the
# recordings, so a cache made by older code is not reused. 2: the wrist's yaw turn is a
# first-order approach (vla_jax.sim.teleop.yaw_weight), held from the grasp on, instead of a
# smoothstep over the reach.
RECORDING_VERSION = 2


def task_names(task: str) -> list[str]:
    """`data.task` is one simulator task or several joined by "+" ("pick+pass": episodes of each,
    every one with its own prompt, as the paper trained the model it drove with the planner)."""
    return task.split("+")


def dataset_name(task: str, collaborators: tuple[str, ...], episodes: int, seed: int, image_size: int) -> str:
    return f"sim-v{RECORDING_VERSION}-{task}-{''.join(collaborators)}-{episodes}ep-s{seed}-{image_size}px"


def ensure_dataset(
    root: str | os.PathLike, task: str, collaborators: tuple[str, ...], episodes: int, seed: int,
    val_fraction: float, chunk: int, image_size: int = 128, workers: int = 2,
) -> Path:
    """The dataset folder (holding tfds/ and stats.json), generating it if it is not cached."""
    root = Path(root).absolute()
    final = root / dataset_name(task, collaborators, episodes, seed, image_size)
    dataset_dir = final / "dataset"
    if (dataset_dir / STATS_FILE).exists():
        if not stats_are_current(dataset_dir):
            print(f"{dataset_dir}: recomputing {STATS_FILE} written by older code (the recordings are reused)")
            refresh_stats(dataset_dir)
        return dataset_dir
    if final.exists():
        raise FileExistsError(
            f"{final}: exists but holds no {STATS_FILE}; it is not a finished dataset (remove it "
            "to regenerate)"
        )
    # Imported here: a cached dataset needs no simulator (nor MuJoCo, whose GL backend must be
    # chosen before it is first imported).
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vla_jax.sim.generate import episode_targets, generate

    root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=root, prefix=f".{final.name}.tmp-"))
    try:
        raw_dirs = []
        for index, collaborator in enumerate(collaborators):
            for t, one_task in enumerate(task_names(task)):
                print(f"generating {episodes} simulated '{one_task}' episodes with collaborator {collaborator} "
                      f"into {final} (cached for later runs)")
                raw_dirs.append(work / "raw" / one_task / collaborator)
                results = generate(one_task, collaborator, raw_dirs[-1], episode_targets(one_task, episodes, None),
                                   workers=workers, image_size=image_size, seed=seed * 100_000 + index * 10_000 + t * 1000)
                failed = [r["index"] for r in results if r["path"] is None]
                if failed:
                    raise RuntimeError(f"the simulated teleoperator failed '{one_task}' episodes {failed} of "
                                       f"collaborator {collaborator} after every retry; try another data.seed")
        processed = work / "dataset"
        for raw in raw_dirs:
            postprocess(raw, processed, on_error="fail")
        build_dataset(processed, processed, val_fraction=val_fraction, seed=seed, chunk=chunk)
        os.replace(work, final)
    finally:
        if work.exists():
            shutil.rmtree(work)
    return dataset_dir


def training_dataset(data: DataConfig) -> Path:
    return ensure_dataset(data.root, data.task, data.collaborators, data.episodes, data.seed,
                          data.val_fraction, data.chunk, data.sim_image_size, data.workers)


def heldout_datasets(data: DataConfig) -> dict[str, Path]:
    """{collaborator: dataset folder} of the evaluation-only collaborators (all their episodes unseen)."""
    return {
        c: ensure_dataset(data.root, data.task, (c,), data.heldout_episodes, data.seed + 1,
                          data.val_fraction, data.chunk, data.sim_image_size, data.workers)
        for c in data.heldout_collaborators
    }
