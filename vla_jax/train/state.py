"""The train state: trainable and frozen parameters kept apart, optimizer state, step and RNG.

Splitting the parameters by the model's trainable mask (instead of masking updates) means the
optimizer state and the gradients exist only for trainable leaves: with LoRA on a 7B model the
frozen base is never differentiated, never duplicated in Adam moments, and stays in bfloat16.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

Params = Any  # nested dict of arrays, as linen's init returns


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer steps taken
    trainable: Params  # the leaves the mask marks trainable (float32 masters)
    frozen: Params  # every other leaf (bfloat16 by default)
    opt_state: optax.OptState
    rng: jax.Array  # uint32 [2]: the run's base key; per-step keys are fold_in(rng, step)

    @property
    def params(self) -> Params:
        return merge_params(self.trainable, self.frozen)


def _flat(tree: Params) -> dict[tuple[str, ...], Any]:
    return traverse_util.flatten_dict(tree) if tree else {}


def split_params(params: Params, mask: Params) -> tuple[Params, Params]:
    """Splits `params` into (trainable, frozen) nested dicts by a same-structured bool mask."""
    flat_params, flat_mask = _flat(params), _flat(mask)
    if set(flat_params) != set(flat_mask):
        missing = sorted("/".join(k) for k in set(flat_params) ^ set(flat_mask))[:5]
        raise ValueError(f"trainable mask and params have different leaves, e.g. {missing}")
    trainable = {k: v for k, v in flat_params.items() if bool(flat_mask[k])}
    frozen = {k: v for k, v in flat_params.items() if not bool(flat_mask[k])}
    if not trainable:
        raise ValueError("the trainable mask selects no parameter; nothing would be trained")
    return traverse_util.unflatten_dict(trainable), traverse_util.unflatten_dict(frozen) if frozen else {}


def merge_params(trainable: Params, frozen: Params) -> Params:
    """The inverse of `split_params`: one nested dict holding every leaf."""
    return traverse_util.unflatten_dict({**_flat(frozen), **_flat(trainable)})


def overlay_params(params: Params, pretrained: Params) -> Params:
    """`params` with the leaves `pretrained` holds at the same paths, cast to `params`' dtypes
    (shapes checked by the caller, `vla_jax.weights.pretrained`); every other leaf kept as is."""
    given = _flat(pretrained)
    return traverse_util.unflatten_dict({k: given[k].astype(v.dtype) if k in given else v
                                         for k, v in _flat(params).items()})


def cast_floating(tree: Params, dtype: Any) -> Params:
    def cast(x):
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree.map(cast, tree)


def create_train_state(
    params: Params,
    trainable_mask: Params,
    optimizer: optax.GradientTransformation,
    rng: jax.Array,
    frozen_dtype: str = "bfloat16",
) -> TrainState:
    """A step-0 state: trainable leaves in float32, frozen ones cast to `frozen_dtype`."""
    trainable, frozen = split_params(params, trainable_mask)
    trainable = cast_floating(trainable, jnp.float32)
    frozen = cast_floating(frozen, jnp.dtype(frozen_dtype))
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        trainable=trainable,
        frozen=frozen,
        opt_state=optimizer.init(trainable),
        rng=jnp.asarray(rng, jnp.uint32),
    )


def count_params(tree: Params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))
