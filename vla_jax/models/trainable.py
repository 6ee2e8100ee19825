"""Which parameters train, and in which precision (the paper's recipe: LoRA + FiLM + new modules).

Trainable: every LoRA adapter leaf, every FiLM projection, and the modules that have no
pretrained weights (proprio projector, action head, hand head). Everything else is the frozen
pretrained base, which may be cast to bfloat16 as the paper does. `train_base=True` trains every
parameter (models trained from scratch, as in the CPU experiments). The optimizer uses the mask
with `optax.masked` / `optax.multi_transform`, or trains `split_trainable(...)[0]` alone.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import traverse_util

from vla_jax.models.lora import is_lora_path, merge_trees

NEW_MODULES = ("proprio_projector", "action_head", "hand_head")


def is_trainable_path(path: tuple[str, ...]) -> bool:
    return is_lora_path(path) or "film" in path or path[0] in NEW_MODULES


def trainable_mask(params: dict, *, train_base: bool = False) -> dict:
    """A pytree of bools with the structure of `params`: true where a leaf is trained."""
    flat = traverse_util.flatten_dict(params)
    return traverse_util.unflatten_dict({k: train_base or is_trainable_path(k) for k in flat})


def split_trainable(params: dict, *, train_base: bool = False) -> tuple[dict, dict]:
    """(trainable, frozen): disjoint nested dicts; `merge_trees(trainable, frozen)` restores `params`."""
    flat = traverse_util.flatten_dict(params)
    trainable = {k: v for k, v in flat.items() if train_base or is_trainable_path(k)}
    frozen = {k: v for k, v in flat.items() if k not in trainable}
    return traverse_util.unflatten_dict(trainable), traverse_util.unflatten_dict(frozen)


def cast_params(params: dict, *, frozen_dtype: Any = jnp.bfloat16, trainable_dtype: Any = jnp.float32,
                train_base: bool = False) -> dict:
    """Cast the frozen base and the trainable leaves to their own dtypes (paper: bf16 base, f32 trainables)."""
    trainable, frozen = split_trainable(params, train_base=train_base)
    cast = lambda tree, dtype: jax.tree.map(lambda x: x.astype(dtype), tree)
    return merge_trees(cast(trainable, trainable_dtype), cast(frozen, frozen_dtype))
