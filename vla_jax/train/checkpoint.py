"""Orbax checkpoints of a run: the train state plus JSON metadata, every N steps, keep last k.

Each checkpoint is a step directory with two items and a manifest:
- `state`: the TrainState pytree (trainable and frozen params, optimizer state, step, RNG key),
  restored against an abstract tree so dtypes (bf16 frozen weights) and shardings come back
  exactly;
- `meta`: JSON with the run config, the model config, the dataset statistics, what serving the
  checkpoint needs, the loader position and the step;
- `checksums.json`: the size and SHA-256 of every file of the step, written last.

`restore_params` reads the parameters alone (inference needs neither the optimizer nor its config).

Orbax writes a step into a temporary directory and renames it when complete; orbax 0.12.8
checksums only the index of each array shard, not the data, so a flipped byte in a parameter file
would load silently. The manifest closes that gap and is the completion marker: a step folder
without one (a run killed between orbax's rename and the manifest, an empty folder, a stale
temporary directory) is ignored by `latest_step` and replaced when the trainer reaches that step
again, and every restore first checks each file against it, refusing a missing, truncated or
altered file by name.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from vla_jax.atomic import write_json
from vla_jax.train.state import Params, TrainState, merge_params

PARAM_ITEMS = ("trainable", "frozen")  # the TrainState fields that hold the model's parameters

MANIFEST = "checksums.json"
CHECKPOINTS_DIR = "checkpoints"  # <run>/checkpoints/<step>/


class CheckpointError(ValueError):
    """A step folder that fails verification; the message names the file and what is wrong."""


def _digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _files(step_dir: str) -> list[str]:
    """Every file under `step_dir` but the manifest, as sorted relative paths."""
    found = []
    for root, _, names in os.walk(step_dir):
        for name in names:
            relative = os.path.relpath(os.path.join(root, name), step_dir)
            if relative != MANIFEST:
                found.append(relative)
    return sorted(found)


def write_manifest(step_dir: str) -> None:
    """Records every file's size and digest, atomically (a half-written manifest never exists)."""
    files = {name: {"size": os.path.getsize(os.path.join(step_dir, name)),
                    "sha256": _digest(os.path.join(step_dir, name))} for name in _files(step_dir)}
    write_json(os.path.join(step_dir, MANIFEST), {"algorithm": "sha256", "files": files}, indent=1, sort_keys=True)


def verify(step_dir: str) -> None:
    """Raises CheckpointError naming the first file of `step_dir` that differs from its manifest."""
    manifest_path = os.path.join(step_dir, MANIFEST)
    try:
        with open(manifest_path, encoding="utf-8") as f:
            files = json.load(f)["files"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"checkpoint {step_dir}: cannot read {manifest_path} ({err})") from None
    for name, expected in sorted(files.items()):
        path = os.path.join(step_dir, name)
        if not os.path.isfile(path):
            raise CheckpointError(f"checkpoint {step_dir}: {path} is missing (deleted after the save)")
        size = os.path.getsize(path)
        if size != expected["size"]:
            raise CheckpointError(f"checkpoint {step_dir}: {path} is truncated or extended: {size} bytes, "
                                  f"the save wrote {expected['size']}")
        try:
            digest = _digest(path)
        except OSError as err:
            raise CheckpointError(f"checkpoint {step_dir}: cannot read {path} ({err.strerror})") from None
        if digest != expected["sha256"]:
            raise CheckpointError(f"checkpoint {step_dir}: {path} is corrupted (its SHA-256 differs from "
                                  "the one recorded at save time)")


def step_folders(directory: str) -> list[int]:
    """Every step-numbered folder of a checkpoints directory, complete or not."""
    if not os.path.isdir(directory):
        return []
    return sorted(int(name) for name in os.listdir(directory)
                  if name.isdigit() and os.path.isdir(os.path.join(directory, name)))


def complete_steps(directory: str) -> list[int]:
    """The steps whose manifest was written (see the module docstring)."""
    return [step for step in step_folders(directory) if os.path.isfile(os.path.join(directory, str(step), MANIFEST))]


class Checkpointer:
    def __init__(self, directory: str | os.PathLike, keep: int = 3, save_every: int = 0):
        # orbax needs an absolute path (a relative one fails inside its background thread).
        self.directory = os.path.abspath(os.fspath(directory))
        self.save_every = save_every
        self.keep = keep
        # Retention is ours (`_finish_pending`): orbax's max_to_keep would count incomplete folders.
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(create=True, cleanup_tmp_directories=True),
            item_names=("state", "meta"),
        )
        self._pending: int | None = None  # a step saved asynchronously, its manifest not yet written
        # In a multi-host run every process saves its shards; one writes manifests and deletes.
        self._writer = jax.process_index() == 0
        self._verified: set[int] = set()

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def step_folders(self) -> list[int]:
        return step_folders(self.directory)

    def all_steps(self) -> list[int]:
        return complete_steps(self.directory)

    def latest_step(self) -> int | None:
        steps = self.all_steps()
        return steps[-1] if steps else None

    def should_save(self, step: int) -> bool:
        return self.save_every > 0 and step % self.save_every == 0

    def save(self, step: int, state: TrainState, meta: dict[str, Any]) -> None:
        """Starts an asynchronous save of `state` and `meta` at `step` (a complete step is kept).

        Incomplete folders from this step on are what an interrupted run left of the steps this
        one now retakes: they go first (orbax also skips a step below its latest folder).
        """
        self._finish_pending()
        if step in self.all_steps():
            return
        complete = set(self.all_steps())
        for stale in self.step_folders():
            if stale >= step and stale not in complete and self._writer:
                shutil.rmtree(self.step_dir(stale))
        self._manager.reload()
        saved = self._manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave({**meta, "step": step})
            ),
        )
        if not saved:
            raise CheckpointError(f"checkpoint {self.step_dir(step)}: orbax declined to save step {step} "
                                  f"(step folders now: {self.step_folders()})")
        self._pending = step

    def poll(self) -> None:
        """Writes the manifest of an asynchronous save that has finished (called every step, so a
        step is complete soon after orbax is done with it rather than at the next save)."""
        if self._pending is not None and not self._manager.is_saving_in_progress():
            self._finish_pending()

    def _finish_pending(self) -> None:
        self._manager.wait_until_finished()
        if self._pending is None:
            return
        if self._writer:
            write_manifest(self.step_dir(self._pending))
            # The oldest complete steps beyond `keep` go, only once a newer one is complete.
            for step in self.all_steps()[:-self.keep]:
                shutil.rmtree(self.step_dir(step))
                self._verified.discard(step)
        self._pending = None
        self._manager.reload()

    def _checked_step(self, step: int | None) -> int:
        latest = self.latest_step()
        step = latest if step is None else step
        if step is None:
            incomplete = self.step_folders()
            detail = f" (step folders {incomplete} have no {MANIFEST}: cut short)" if incomplete else ""
            raise FileNotFoundError(f"no complete checkpoint in {self.directory}{detail}")
        if step not in self.all_steps():
            raise FileNotFoundError(f"checkpoint {self.step_dir(step)}: no complete step {step} "
                                    f"(complete steps: {self.all_steps()})")
        if step not in self._verified:
            verify(self.step_dir(step))
            self._verified.add(step)
        return step

    def restore(self, like: TrainState, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Restores the state shaped, typed and placed like `like` (arrays or abstract arrays)."""
        step = self._checked_step(step)

        def abstract(x):
            sharding = getattr(x, "sharding", None)
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

        restored = self._manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(jax.tree.map(abstract, like)),
                meta=ocp.args.JsonRestore(),
            ),
        )
        return restored["state"], restored["meta"]

    def restore_meta(self, step: int | None = None) -> dict[str, Any]:
        step = self._checked_step(step)
        return self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore_params(self, step: int | None = None) -> Params:
        """The model's parameters alone, as host numpy arrays in their saved dtypes: no optimizer
        state and no model code needed (the checkpoint's own metadata gives the shapes)."""
        step = self._checked_step(step)
        # A manager of its own: this one's "state" handler restores whole trees only.
        manager = ocp.CheckpointManager(self.directory, item_handlers={
            "state": ocp.PyTreeCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()})
        saved = manager.item_metadata(step)["state"]
        like = {name: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), saved[name])
                for name in PARAM_ITEMS if saved.get(name)}
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), like)
        restored = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeRestore(item=like, restore_args=restore_args, partial_restore=True)))["state"]
        manager.close()
        return merge_params(restored.get("trainable", {}), restored.get("frozen", {}))

    def wait(self) -> None:
        self._finish_pending()

    def close(self) -> None:
        self._finish_pending()
        self._manager.close()
