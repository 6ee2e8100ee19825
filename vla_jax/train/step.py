"""The data-parallel train step: a per-device step, gradients and metrics averaged over `data`.

The step is written in the pmap style, one program per device on its shard of the batch with
explicit collectives over a named axis, and run through `jax.shard_map` over a one-axis mesh of
every device (with JAX >= 0.10 `jax.pmap` is itself built on jit + shard_map; calling shard_map
directly keeps the state as ordinary replicated global arrays that orbax saves as they are).
Multi-host runs use the same code: after `jax.distributed.initialize()` the mesh spans every
host's devices, each host feeds its own slice of the global batch and `lax.pmean` reduces over
all of them.

Gradient accumulation splits each device's shard into `accum_steps` equal micro-batches scanned
in sequence; the step's gradient is the mean of the micro-batch gradients, which equals the
gradient of the whole batch for a loss that is a mean over examples.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vla_jax.train.state import Params, TrainState, merge_params

AXIS = "data"
Batch = Mapping[str, Any]
# loss_fn(params, batch, rng) -> (scalar loss, {name: scalar}); the batch is one micro-batch.
LossFn = Callable[[Params, Batch, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


def initialize_multihost() -> None:
    """Joins a multi-host run when the environment describes one; a no-op on a single host.

    Set `JAX_COORDINATOR_ADDRESS=host:port` (process 0's address), `JAX_NUM_PROCESSES` and
    `JAX_PROCESS_ID` on every host, then start the same command on each: the mesh then spans
    every host's devices. (Under a cluster JAX auto-detects, e.g. SLURM, the last two may be
    left out.)
    """
    if "JAX_COORDINATOR_ADDRESS" not in os.environ:
        return
    count, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
    jax.distributed.initialize(
        num_processes=int(count) if count is not None else None,
        process_id=int(index) if index is not None else None,
    )


class DataParallel:
    """A one-axis mesh named `data` over all devices, with placement helpers."""

    def __init__(self, devices: list[jax.Device] | None = None):
        self.mesh = Mesh(np.array(devices if devices is not None else jax.devices()), (AXIS,))

    @property
    def num_devices(self) -> int:
        return self.mesh.size

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, P())

    def replicate(self, tree: Any) -> Any:
        """Places every leaf whole on every device."""
        return jax.device_put(tree, self.replicated)

    def shard_batch(self, host_batch: Batch) -> dict[str, jax.Array]:
        """Places this host's slice of the global batch along `data` (leading axis split)."""
        sharding = NamedSharding(self.mesh, P(AXIS))
        local = self.num_devices // jax.process_count()
        out = {}
        for key, value in host_batch.items():
            value = np.asarray(value)
            if value.shape[0] % local:
                raise ValueError(
                    f"batch['{key}'] has {value.shape[0]} examples on this host, not divisible by "
                    f"its {local} devices; pick train.batch_size as a multiple of the device count"
                )
            out[key] = jax.make_array_from_process_local_data(sharding, value)
        return out

    def fetch(self, tree: Any) -> Any:
        """Replicated or sharded device arrays back as host numpy arrays."""
        return jax.tree.map(np.asarray, jax.device_get(tree))


def _split_micro(batch: Batch, accum_steps: int) -> dict[str, jax.Array]:
    def split(x):
        if x.shape[0] % accum_steps:
            raise ValueError(
                f"per-device batch of {x.shape[0]} does not split into {accum_steps} micro-batches"
            )
        return x.reshape(accum_steps, x.shape[0] // accum_steps, *x.shape[1:])

    return {k: split(v) for k, v in batch.items()}


def make_train_step(
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    parallel: DataParallel,
    accum_steps: int = 1,
) -> Callable[[TrainState, Batch], tuple[TrainState, dict[str, jax.Array]]]:
    """Returns jit(step)(state, sharded_batch) -> (new_state, metrics); the state is donated.

    Metrics hold every term `loss_fn` reports (averaged over micro-batches and devices), plus
    `loss`, `grad_norm` (of the averaged gradient, before clipping).
    """

    def per_device(state: TrainState, batch: Batch):
        step_rng = jax.random.fold_in(state.rng, state.step)
        device_rng = jax.random.fold_in(step_rng, jax.lax.axis_index(AXIS))
        micro = _split_micro(batch, accum_steps)

        def loss_of(trainable, micro_batch, rng):
            loss, terms = loss_fn(merge_params(trainable, state.frozen), micro_batch, rng)
            return loss, {**terms, "loss": loss}

        grad_fn = jax.value_and_grad(loss_of, has_aux=True)

        def micro_step(index):
            micro_batch = jax.tree.map(lambda x: x[index], micro)
            (_, metrics), grads = grad_fn(local_trainable, micro_batch, jax.random.fold_in(device_rng, index))
            return grads, metrics

        # Differentiate a per-device copy of the parameters, as pmap does: the gradient is then
        # this device's own, and the one reduction is the explicit pmean below (differentiating
        # the replicated value would make shard_map insert an implicit psum instead).
        local_trainable = jax.lax.pcast(state.trainable, (AXIS,), to="varying")
        # The first micro-batch outside the loop gives the carries their types (device-varying).
        grads, metrics = micro_step(0)
        if accum_steps > 1:
            def accumulate(carry, index):
                more = micro_step(index)
                return jax.tree.map(jnp.add, carry, more), None

            (grads, metrics), _ = jax.lax.scan(accumulate, (grads, metrics), jnp.arange(1, accum_steps))
        grads = jax.lax.pmean(jax.tree.map(lambda g: g / accum_steps, grads), AXIS)
        metrics = jax.lax.pmean(jax.tree.map(lambda m: m / accum_steps, metrics), AXIS)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        new_state = state.replace(
            step=state.step + 1,
            trainable=optax.apply_updates(state.trainable, updates),
            opt_state=opt_state,
        )
        return new_state, {**metrics, "grad_norm": optax.tree.norm(grads)}

    sharded = jax.shard_map(
        per_device, mesh=parallel.mesh, in_specs=(P(), P(AXIS)), out_specs=(P(), P())
    )
    return jax.jit(sharded, donate_argnums=(0,))


def make_predict_step(
    predict_fn: Callable[[Params, Batch], Any], parallel: DataParallel
) -> Callable[[Params, Batch], Any]:
    """Returns jit(predict)(params, sharded_batch) -> per-example outputs, sharded along `data`."""
    sharded = jax.shard_map(
        predict_fn, mesh=parallel.mesh, in_specs=(P(), P(AXIS)), out_specs=P(AXIS)
    )
    return jax.jit(sharded)
