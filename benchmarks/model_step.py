"""Time one training step (forward, backward, Adam) of a named model size on this machine.

    python benchmarks/model_step.py --size small --batch 16 --images 2 [--out results.json]

The loss is a stand-in with the real shapes (L1 on actions, L2 on keypoints); what is measured is
the model's cost. Reports the compile time and the median of the timed steps.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vla_jax.models import sizes, vla
from vla_jax.models.trainable import trainable_mask


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", default="small")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--images", type=int, default=2)
    parser.add_argument("--prompt", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--train-base", action="store_true", help="train every parameter (from scratch)")
    parser.add_argument("--out")
    args = parser.parse_args()

    config = sizes.get_config(args.size)
    params = vla.init(jax.random.key(0), config)
    mask = trainable_mask(params, train_base=args.train_base)
    optimizer = optax.masked(optax.adam(3e-4), mask)
    opt_state = optimizer.init(params)
    batch = vla.example_batch(config, args.batch, args.images, args.prompt)
    target = jnp.zeros((args.batch, config.chunk, config.action_dim))

    def loss_fn(p, b):
        out, _ = vla.apply(p, b, config, train=True)
        return jnp.mean(jnp.abs(out["actions"] - target)) + jnp.mean(out["hand_keypoints"] ** 2)

    @jax.jit
    def step(p, s, b):
        loss, grads = jax.value_and_grad(loss_fn)(p, b)
        grads = jax.tree.map(lambda g, m: g if m else jnp.zeros_like(g), grads, mask)
        updates, s = optimizer.update(grads, s, p)
        return optax.apply_updates(p, updates), s, loss

    start = time.perf_counter()
    params, opt_state, loss = step(params, opt_state, batch)
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - start
    # CPU seconds as well as wall seconds: on a shared machine the wall clock measures the load,
    # while CPU time per step bounds what the step costs with the cores to itself.
    times, cpu_times = [], []
    for _ in range(args.steps):
        start, cpu_start = time.perf_counter(), time.process_time()
        params, opt_state, loss = step(params, opt_state, batch)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - cpu_start)
    n = sum(x.size for x in jax.tree.leaves(params))
    result = {"size": args.size, "batch": args.batch, "images": args.images, "prompt": args.prompt,
              "train_base": args.train_base, "params": n, "compile_s": round(compile_s, 2),
              "step_s_median": round(float(np.median(times)), 4), "step_s_min": round(min(times), 4),
              "step_cpu_s_median": round(float(np.median(cpu_times)), 4), "cpus": os.cpu_count(),
              "load_average_1m": round(os.getloadavg()[0], 2),
              "sequence_length": config.sequence_length(args.images, args.prompt), "device": str(jax.devices()[0])}
    print(json.dumps(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
