"""A small linen MLP regression task shared by the trainer tests (independent of the VLA model)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class MLP(nn.Module):
    @nn.compact
    def __call__(self, x, *, train: bool = False, rng=None):
        x = nn.gelu(nn.Dense(16, name="hidden")(x))
        if train and rng is not None:
            # Dropout-like noise: proves the step's RNG is threaded and reproducible.
            x = x * (1.0 + 0.1 * jax.random.normal(rng, x.shape))
        return nn.Dense(2, name="out")(x)


def init_mlp(seed: int = 0):
    params = MLP().init(jax.random.PRNGKey(seed), jnp.zeros((1, 3)))
    # Freeze the hidden layer: only the output layer is trainable.
    mask = jax.tree_util.tree_map_with_path(
        lambda path, _: "out" in jax.tree_util.keystr(path), params
    )
    return params, mask


def mse_loss(params, batch, rng):
    pred = MLP().apply(params, batch["x"])
    err = pred - batch["y"]
    mse = jnp.mean(err**2)
    l1 = jnp.mean(jnp.abs(err))
    return mse + 0.5 * l1, {"mse": mse, "l1": l1}


def noisy_loss(params, batch, rng):
    pred = MLP().apply(params, batch["x"], train=True, rng=rng)
    mse = jnp.mean((pred - batch["y"]) ** 2)
    return mse, {"mse": mse}


def make_batches(n_batches: int, batch_size: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(3, 2)).astype(np.float32)
    out = []
    for _ in range(n_batches):
        x = rng.normal(size=(batch_size, 3)).astype(np.float32)
        out.append({"x": x, "y": np.tanh(x @ w)})
    return out


class CyclingBatches:
    """A deterministic BatchSource over a fixed list; its position is the index of the next batch."""

    def __init__(self, batches):
        self._batches = batches
        self._index = 0

    def __iter__(self):
        return self

    def __next__(self):
        batch = self._batches[self._index % len(self._batches)]
        self._index += 1
        return batch

    def get_state(self):
        return {"index": self._index}

    def set_state(self, state):
        self._index = int(state["index"])


def mlp_task(batches, loss_fn=None, evaluate=None):
    from vla_jax.train.trainer import Task

    def init(rng):
        return MLP().init(rng, jnp.zeros((1, 3)))

    def mask(params):
        return jax.tree_util.tree_map_with_path(lambda p, _: "out" in jax.tree_util.keystr(p), params)

    return Task(init=init, trainable_mask=mask, loss_fn=loss_fn or noisy_loss,
                batches=CyclingBatches(batches), evaluate=evaluate, meta={"config": {"name": "mlp"}})
