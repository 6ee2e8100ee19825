"""Orbax checkpoints of a run: the train state plus JSON metadata, every N steps, keep last k.

Each checkpoint is a step directory with two items:
- `state`: the TrainState pytree (trainable and frozen params, optimizer state, step, RNG key),
  restored against an abstract tree so dtypes (bf16 frozen weights) and shardings come back
  exactly;
- `meta`: JSON with the run config, the dataset statistics, the loader position and the step.

Orbax writes a step into a temporary directory and renames it when complete, so a run killed
mid-save leaves the previous checkpoint as the latest one; the stale temporary directory is
ignored by `latest_step` and by a resumed run.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from vla_jax.train.state import TrainState


class Checkpointer:
    def __init__(self, directory: str | os.PathLike, keep: int = 3, save_every: int = 0):
        # orbax needs an absolute path (a relative one fails inside its background thread).
        self.directory = os.path.abspath(os.fspath(directory))
        self.save_every = save_every
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep, create=True, cleanup_tmp_directories=True
            ),
            item_names=("state", "meta"),
        )

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def should_save(self, step: int) -> bool:
        return self.save_every > 0 and step % self.save_every == 0

    def save(self, step: int, state: TrainState, meta: dict[str, Any]) -> None:
        """Starts an asynchronous save of `state` and `meta` at `step` (overwriting nothing)."""
        if step in self._manager.all_steps():
            return
        self._manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave({**meta, "step": step})
            ),
        )

    def restore(self, like: TrainState, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Restores the state shaped, typed and placed like `like` (arrays or abstract arrays)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint to resume from in {self.directory}")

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
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        return self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()
