"""LoRA: a low-rank update on every linear layer, kept in leaves of its own so it can be split off.

Every linear layer of the model is `Dense` below. With rank r > 0 it owns, beside `kernel` [I, O]
(and `bias` [O]), two adapter leaves `lora_a` [I, r] and `lora_b` [r, O]; the output is
`x @ kernel + (alpha / r) * (x @ lora_a) @ lora_b`. `lora_b` starts at zero, so a fresh adapter is
an exact no-op (Hu et al. 2021). The adapter leaves are found by name, which makes the LoRA
subtree separable (`split_lora`) and mergeable back into the kernels for inference (`merge_lora`).
Layer stacks under `lax.scan` carry a leading layer axis on every leaf; the helpers broadcast over it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import traverse_util

LORA_LEAVES = ("lora_a", "lora_b")


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """Rank 0 turns LoRA off (no adapter leaves are created). Paper/OFT default: r=32, alpha=16."""

    rank: int = 32
    alpha: float = 16.0

    @property
    def scale(self) -> float:
        return self.alpha / self.rank


class Dense(nn.Module):
    """A linear layer with an optional LoRA adapter.

    The adapter is used whenever its leaves are present in the parameters, so merged parameters
    (`merge_lora`, which removes them) run through the same module and config unchanged.
    """

    features: int
    lora: LoRAConfig
    use_bias: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (fan_in, self.features), jnp.float32)
        y = jnp.dot(x.astype(self.dtype), kernel.astype(self.dtype))
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
            y = y + bias.astype(self.dtype)
        has_adapter = self.has_variable("params", "lora_a") if not self.is_initializing() else self.lora.rank > 0
        if has_adapter:
            a = self.param("lora_a", nn.initializers.he_uniform(), (fan_in, self.lora.rank), jnp.float32)
            b = self.param("lora_b", nn.initializers.zeros, (self.lora.rank, self.features), jnp.float32)
            down = jnp.dot(x.astype(self.dtype), a.astype(self.dtype))
            y = y + self.lora.scale * jnp.dot(down, b.astype(self.dtype))
        return y


def is_lora_path(path: tuple[str, ...]) -> bool:
    return path[-1] in LORA_LEAVES


def split_lora(params: dict) -> tuple[dict, dict]:
    """(base, adapters): two nested dicts with disjoint leaves; `merge_trees` inverts it."""
    flat = traverse_util.flatten_dict(params)
    base = {k: v for k, v in flat.items() if not is_lora_path(k)}
    adapters = {k: v for k, v in flat.items() if is_lora_path(k)}
    return traverse_util.unflatten_dict(base), traverse_util.unflatten_dict(adapters)


def merge_trees(*trees: dict) -> dict:
    """Union of nested dicts with disjoint leaves (the inverse of `split_lora` / `split_trainable`)."""
    flat: dict = {}
    for tree in trees:
        for key, value in traverse_util.flatten_dict(tree).items():
            if key in flat:
                raise ValueError(f"merge_trees: leaf {'/'.join(key)} is present in more than one tree")
            flat[key] = value
    return traverse_util.unflatten_dict(flat)


def merge_lora(params: dict, lora: LoRAConfig) -> dict:
    """Fold every adapter into its kernel (`kernel + alpha / r * a @ b`) and drop the adapter leaves.

    The result runs through the same model and config (Dense skips absent adapters) and computes
    the same function up to float rounding; use it for inference.
    """
    flat = traverse_util.flatten_dict(params)
    merged = {}
    for key, value in flat.items():
        if is_lora_path(key):
            continue
        if key[-1] == "kernel" and key[:-1] + ("lora_a",) in flat:
            a = flat[key[:-1] + ("lora_a",)]
            b = flat[key[:-1] + ("lora_b",)]
            delta = jnp.einsum("...ir,...ro->...io", a.astype(jnp.float32), b.astype(jnp.float32))
            scale = lora.alpha / a.shape[-1]  # the adapter's own rank, as Dense applies it
            value = (value.astype(jnp.float32) + scale * delta).astype(value.dtype)
        merged[key] = value
    return traverse_util.unflatten_dict(merged)
