"""The simulator dataset a run needs, generated on first use and cached under `data/`.

A cached folder's name is its identity: every field that changes its content is in the name, so
every run that asks for the same data reuses it and a different request never reads or
overwrites it. The recordings depend on the recording version, task, collaborators, episodes,
seed and image size; the built dataset also on the split (`data.val_fraction`, with `data.seed`)
and on `data.chunk` (its compact-action statistics), so it has a folder of its own per split and
chunk beside the recordings they share:

    data/sim-v<version>-<task>-<collaborators>-<episodes>ep-s<seed>-<image size>px/
        raw/<task>/<collaborator>/*.h5  raw HDF5 recordings (vla_jax.sim.generate)
        dataset/                   post-processed trajectories/ and report.json (vla_jax.data.postprocess)
        dataset-val<fraction>-chunk<K>/  tfds/ and stats.json (vla_jax.data.build)

The other `data.*` fields (cameras, history, max_prompt_len, workers) are read by the loader or
the generator's process pool and change nothing on disk. Folders appear under their final names
only when complete (vla_jax.data.staging), so an interrupted generation or build is redone
rather than half-used.
"""

from __future__ import annotations

import os
from pathlib import Path

from vla_jax.config.overrides import ConfigError
from vla_jax.data.build import build_dataset, refresh_stats
from vla_jax.data.postprocess import postprocess
from vla_jax.data.staging import staged
from vla_jax.data.stats import STATS_FILE, stats_are_current
from vla_jax.experiment.config import DataConfig


# What the simulator and its scripted teleoperator record. Bumped whenever they change the
# recordings, so a cache made by older code is not reused. 2: the wrist's yaw turn is a
# first-order approach (vla_jax.sim.teleop.yaw_weight), held from the grasp on, instead of a
# smoothstep over the reach.
RECORDING_VERSION = 2
PROCESSED = "dataset"  # the post-processed trajectories inside a cached folder


def task_names(task: str) -> list[str]:
    """`data.task` is one simulator task or several joined by "+" ("pick+pass": episodes of each,
    every one with its own prompt, as the paper trained the model it drove with the planner)."""
    return task.split("+")


def dataset_name(task: str, collaborators: tuple[str, ...], episodes: int, seed: int, image_size: int,
                 dart_noise: float = 0.0) -> str:
    dart = f"-dart{dart_noise:g}" if dart_noise else ""
    return f"sim-v{RECORDING_VERSION}-{task}-{''.join(collaborators)}-{episodes}ep-s{seed}-{image_size}px{dart}"


def build_name(val_fraction: float, chunk: int) -> str:
    """The built dataset's folder inside a cached one: one per split fraction and action chunk."""
    return f"{PROCESSED}-val{val_fraction:g}-chunk{chunk}"


def ensure_dataset(
    root: str | os.PathLike, task: str, collaborators: tuple[str, ...], episodes: int, seed: int,
    val_fraction: float, chunk: int, image_size: int = 128, workers: int = 2, dart_noise: float = 0.0,
) -> Path:
    """The built dataset folder (holding tfds/ and stats.json), generating and building it if it is
    not cached."""
    final = Path(root).absolute() / dataset_name(task, collaborators, episodes, seed, image_size, dart_noise)
    processed, dataset_dir = final / PROCESSED, final / build_name(val_fraction, chunk)
    if (dataset_dir / STATS_FILE).exists():
        if not stats_are_current(dataset_dir):
            print(f"{dataset_dir}: recomputing {STATS_FILE} written by older code (the recordings are reused)")
            refresh_stats(processed, dataset_dir)
        return dataset_dir
    if not final.exists():
        _simulate(final, task, collaborators, episodes, seed, image_size, workers, dart_noise)
    elif not (processed / "report.json").exists():
        raise FileExistsError(f"{final}: exists but holds no {PROCESSED}/report.json; it is not a finished "
                              "simulated dataset (remove it to regenerate)")
    print(f"building {dataset_dir.name} (split {val_fraction:g}, chunk {chunk}) from {processed}")
    build_dataset(processed, dataset_dir, val_fraction=val_fraction, seed=seed, chunk=chunk)
    return dataset_dir


def _simulate(final: Path, task: str, collaborators: tuple[str, ...], episodes: int, seed: int,
              image_size: int, workers: int, dart_noise: float) -> None:
    """Record and post-process the episodes into `final` (raw/ and dataset/), published whole."""
    # Imported here: a cached dataset needs no simulator.
    from vla_jax.sim.generate import episode_targets, generate

    with staged(final) as work:
        raw_dirs = []
        for index, collaborator in enumerate(collaborators):
            for t, one_task in enumerate(task_names(task)):
                print(f"generating {episodes} simulated '{one_task}' episodes with collaborator {collaborator} "
                      f"into {final} (cached for later runs)")
                raw_dirs.append(work / "raw" / one_task / collaborator)
                results = generate(one_task, collaborator, raw_dirs[-1], episode_targets(one_task, episodes, None),
                                   workers=workers, image_size=image_size, seed=seed * 100_000 + index * 10_000 + t * 1000,
                                   dart_noise=dart_noise)
                failed = [r["index"] for r in results if r["path"] is None]
                if failed:
                    raise RuntimeError(f"the simulated teleoperator failed '{one_task}' episodes {failed} of "
                                       f"collaborator {collaborator} after every retry; try another data.seed")
        postprocess(raw_dirs, work / PROCESSED, on_error="fail")


def training_dataset(data: DataConfig) -> Path:
    """`data.dataset` where given, else the simulator dataset the config describes."""
    if data.dataset:
        folder = Path(data.dataset).absolute()
        if not (folder / STATS_FILE).exists():
            raise ConfigError(f"{folder}: field 'data.dataset': no {STATS_FILE}; expected a dataset folder "
                              f"(python -m vla_jax.data.build, or python -m vla_jax.data.lerobot import)")
        return folder
    return ensure_dataset(data.root, data.task, data.collaborators, data.episodes, data.seed,
                          data.val_fraction, data.chunk, data.sim_image_size, data.workers, data.dart_noise)


def heldout_datasets(data: DataConfig) -> dict[str, Path]:
    """{collaborator: dataset folder} of the evaluation-only collaborators (all their episodes unseen)."""
    return {
        c: ensure_dataset(data.root, data.task, (c,), data.heldout_episodes, data.seed + 1,
                          data.val_fraction, data.chunk, data.sim_image_size, data.workers)
        for c in data.heldout_collaborators
    }
