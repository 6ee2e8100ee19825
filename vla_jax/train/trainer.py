"""The training loop, generic over a task: init, loss, batches, evaluation.

The loop owns everything a run needs besides the model: data-parallel placement, the optimizer,
checkpoints (every N steps and at the end, exact resume), metrics.jsonl / TensorBoard / progress
bar, and a clear stop on a non-finite loss or on a step that does not fit the devices' memory.
The VLA wiring (model, action codec, composite loss, offline evaluation) is one `Task` built in
`vla_jax.experiment.task`; the tests drive the same loop with a small MLP task.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Callable, Iterator, Protocol

import jax
import numpy as np

from vla_jax.config.overrides import ConfigError
from vla_jax.train.checkpoint import CHECKPOINTS_DIR, Checkpointer
from vla_jax.train.config import TrainConfig
from vla_jax.train.logging import RunLogger
from vla_jax.train.optimizer import build_optimizer, learning_rate_schedule
from vla_jax.train.state import Params, TrainState, create_train_state, overlay_params
from vla_jax.train.step import Batch, DataParallel, LossFn, make_train_step


class BatchSource(Protocol):
    """An endless iterator of host-local numpy batches whose position can be saved and restored."""

    def __iter__(self) -> Iterator[Batch]: ...

    def __next__(self) -> Batch: ...

    def get_state(self) -> dict[str, Any]:
        """JSON-serialisable position: restoring it makes the next batch the one after the last."""

    def set_state(self, state: dict[str, Any]) -> None: ...


@dataclasses.dataclass
class Task:
    init: Callable[[jax.Array], Params]  # rng -> params
    trainable_mask: Callable[[Params], Params]  # params -> same-structured bools
    loss_fn: LossFn
    batches: BatchSource
    # evaluate(params, step) -> {split: {metric: value}}, e.g. {"val": {...}, "val_B": {...}}
    evaluate: Callable[[Params, int], dict[str, dict[str, float]]] | None = None
    # Saved in every checkpoint beside the state: config, dataset statistics, anything JSON.
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Leaves laid over `init`'s at the same paths (converted pretrained weights). An argument of
    # the compiled step-0 program rather than a constant baked into it.
    pretrained: Params | None = None


class NonFiniteLossError(FloatingPointError):
    """Training stopped on a NaN/inf loss; the message names the step and the last good checkpoint."""


class DeviceMemoryError(MemoryError):
    """A training step did not fit the devices' memory; the message names the batch settings to change."""


def _last_good(checkpoints: Checkpointer, last_saved: int | None) -> str:
    checkpoints.wait()
    return (f"the last good checkpoint is step {last_saved} in {checkpoints.directory}"
            if last_saved is not None else "no checkpoint was written before it")


def _out_of_memory(err: Exception, step: int, config: TrainConfig, devices: int, where: str) -> DeviceMemoryError:
    per_device = config.batch_size // devices
    return DeviceMemoryError(
        f"training step {step} ran out of device memory ({where}): train.batch_size={config.batch_size} "
        f"over {devices} device(s) with train.accum_steps={config.accum_steps} is a micro-batch of "
        f"{per_device // config.accum_steps} a device. Raise train.accum_steps (a divisor of {per_device}), "
        "lower train.batch_size, or recompute more in the backward pass (the VLA's "
        f"model.llm.remat_policy=nothing_saveable). XLA said: {str(err).splitlines()[0]}"
    )


@dataclasses.dataclass
class TrainResult:
    state: TrainState
    final_step: int
    train_metrics: dict[str, float]
    eval_metrics: dict[str, dict[str, float]]


def train(
    task: Task,
    config: TrainConfig,
    run_dir: str | os.PathLike,
    seed: int = 0,
    resume: bool = False,
    parallel: DataParallel | None = None,
) -> TrainResult:
    """Trains `task` for `config.steps` optimizer steps, writing everything under `run_dir`.

    With `resume=True` the run continues from the latest checkpoint in `run_dir` (params,
    optimizer state, step, RNG and loader position), and the steps it then takes are the ones
    an uninterrupted run would have taken. Without it, an existing checkpoint is an error rather
    than being silently overwritten.
    """
    run_dir = os.path.abspath(os.fspath(run_dir))
    parallel = parallel or DataParallel()
    optimizer = build_optimizer(config.optimizer, config.steps)
    schedule = learning_rate_schedule(config.optimizer, config.steps)
    init_rng, train_rng = jax.random.split(jax.random.PRNGKey(seed))
    # One compiled program builds the whole step-0 state on every device (params, split, casts,
    # optimizer state): eager per-leaf ops would each compile a small program of their own.
    def make_state(init_key, train_key, pretrained):
        params = task.init(init_key)
        if pretrained is not None:
            params = overlay_params(params, pretrained)
        # The mask depends only on the parameter paths, so it is concrete even while tracing.
        return create_train_state(params, task.trainable_mask(params), optimizer, train_key, config.frozen_dtype)

    make_state = jax.jit(make_state, out_shardings=parallel.replicated)
    state = make_state(init_rng, train_rng, task.pretrained)

    checkpoints = Checkpointer(
        os.path.join(run_dir, CHECKPOINTS_DIR), keep=config.keep_checkpoints,
        save_every=config.checkpoint_every,
    )
    start = 0
    if checkpoints.step_folders() and not resume:
        raise FileExistsError(
            f"{run_dir} already holds checkpoints (step folders {checkpoints.step_folders()}); "
            "pass --resume to continue it, or choose another --workdir"
        )
    if resume and checkpoints.latest_step() is not None:
        host_state, meta = checkpoints.restore(jax.eval_shape(lambda: state))
        state = parallel.replicate(host_state)
        task.batches.set_state(meta["loader"])
        start = int(meta["step"])
        if start > config.steps:
            raise ConfigError(f"config key 'train.steps': {config.steps} is not allowed for this resumed run "
                              f"(its checkpoint {checkpoints.step_dir(start)} is past it)")

    step_fn = make_train_step(task.loss_fn, optimizer, parallel, config.accum_steps)
    logger = RunLogger(run_dir, config.steps, start, desc=os.path.basename(run_dir) or "train",
                       enabled=jax.process_index() == 0)
    window: list[dict[str, float]] = []
    train_metrics: dict[str, float] = {}
    eval_metrics: dict[str, dict[str, float]] = {}
    last_saved = checkpoints.latest_step()
    try:
        for step in range(start + 1, config.steps + 1):
            checkpoints.poll()
            try:
                state, metrics = step_fn(state, parallel.shard_batch(next(task.batches)))
                metrics = {k: float(v) for k, v in parallel.fetch(metrics).items()}
            except jax.errors.JaxRuntimeError as err:
                if "RESOURCE_EXHAUSTED" not in str(err):
                    raise
                raise _out_of_memory(err, step, config, parallel.num_devices,
                                     _last_good(checkpoints, last_saved)) from err
            if not math.isfinite(metrics["loss"]):
                raise NonFiniteLossError(
                    f"non-finite loss {metrics['loss']} at step {step}; training stopped "
                    f"({_last_good(checkpoints, last_saved)}). Terms: {metrics}"
                )
            window.append(metrics)
            if step % config.log_every == 0 or step == config.steps:
                train_metrics = {k: float(np.mean([m[k] for m in window])) for k in window[0]}
                train_metrics["lr"] = float(schedule(step - 1))
                logger.log(step, "train", train_metrics)
                window = []
            if task.evaluate is not None and (
                step == config.steps or (config.eval_every and step % config.eval_every == 0)
            ):
                eval_metrics = task.evaluate(state.params, step)
                for split, values in eval_metrics.items():
                    logger.log(step, split, values)
            if checkpoints.should_save(step) or step == config.steps:
                # Saved from one host copy: the replicated arrays would be written slice by slice.
                checkpoints.save(step, parallel.fetch(state), {**task.meta, "loader": task.batches.get_state()})
                last_saved = step
            logger.advance(1, metrics["loss"])
        if start == config.steps and task.evaluate is not None:
            # Resumed after the final checkpoint: the final evaluation may not have been written.
            eval_metrics = task.evaluate(state.params, start)
            for split, values in eval_metrics.items():
                logger.log(start, split, values)
    finally:
        logger.close()
        checkpoints.close()
    return TrainResult(state, config.steps, train_metrics, eval_metrics)
