"""LoRA training throughput of the trainer's own step: step time, samples/s, MFU, peak memory.

    python benchmarks/bench_train.py --size paper --images 2 4 --batch-size 6 --out train.json

The step is `vla_jax.train.step.make_train_step` (data parallel over every local device, state
donated) on a `create_train_state` state (trainable LoRA / FiLM / new modules in float32 with
AdamW moments, the frozen base in bfloat16), with random weights and a random batch of the
loader's layout. The loss is the paper's shape (L1 on the action chunk + L2 on the hand head's
keypoints), so the hand head runs as in training. MFU = model FLOPs of the step
(vla_jax.models.flops: forward + the recipe's backward, no remat recomputation) / step time /
the card's measured bf16 matmul rate. `--fit` estimates the largest batch that fits from the
compiled programs' memory analysis (linear in batch) and confirms it with one real step.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from tqdm import tqdm

from benchmarks.bench_infer import model_config
from benchmarks.harness import (enable_compilation_cache, environment, jax_device_info, jax_peak_memory_bytes,
                                measured_matmul_tflops, random_params, time_calls, write_json)
from vla_jax.models import flops, vla
from vla_jax.models.trainable import trainable_mask
from vla_jax.train.config import OptimizerConfig
from vla_jax.train.optimizer import build_optimizer
from vla_jax.train.state import create_train_state
from vla_jax.train.step import DataParallel, make_train_step


def synthetic_batch(config: vla.VLAConfig, batch_size: int, num_images: int, prompt_length: int, seed: int) -> dict:
    """A training batch of the loader's keys and layout (docs/ARCHITECTURE.md), random values."""
    rng = np.random.default_rng(seed)
    b, n, r, k = batch_size, num_images, config.image_size, config.chunk
    pixels = lambda: rng.normal(size=(b, n, r, r, 3)).astype(np.float32)
    return {"pixels_siglip": pixels(), "pixels_dino": pixels(),
            "tokens": rng.integers(3, config.llm.vocab_size, (b, prompt_length), dtype=np.int32),
            "token_mask": np.ones((b, prompt_length), bool),
            "proprio": rng.normal(size=(b, config.proprio_history, 23)).astype(np.float32),
            "actions": rng.normal(size=(b, k, config.action_dim)).astype(np.float32),
            "keypoints": rng.uniform(size=(b, n, 21, 2)).astype(np.float32)}


def make_loss(config: vla.VLAConfig):
    def loss_fn(params, batch, rng):
        outputs, _ = vla.apply(params, batch, config, train=True, rng=rng, hand_head=True)
        action = jnp.mean(jnp.abs(outputs["actions"] - batch["actions"]))
        aux = jnp.mean(jnp.square(outputs["hand_keypoints"] - batch["keypoints"]))
        return action + aux, {"action_l1": action, "aux_l2": aux}
    return loss_fn


def make_state(config: vla.VLAConfig, optimizer, seed: int):
    """A step-0 train state with random weights, made in the leaves' final dtypes (not yet placed)."""
    abstract = jax.eval_shape(lambda: vla.init(jax.random.key(0), config))
    mask = trainable_mask(abstract)
    flat_mask = traverse_util.flatten_dict(mask)
    flat = traverse_util.flatten_dict(abstract)
    shaped = traverse_util.unflatten_dict({
        key: jax.ShapeDtypeStruct(leaf.shape, jnp.float32 if flat_mask[key] else jnp.bfloat16)
        for key, leaf in flat.items()})
    return create_train_state(random_params(shaped, seed), mask, optimizer,
                              jax.random.key_data(jax.random.key(seed)), "bfloat16")


def build_state(config: vla.VLAConfig, optimizer, parallel: DataParallel, seed: int):
    return parallel.replicate(make_state(config, optimizer, seed))


def memory_plan(config, step_fn, optimizer, num_images: int, batch_size: int, args) -> dict:
    """XLA's memory plan of the step for this backend, compiled from shapes alone (nothing is
    allocated, so a 7B step can be planned on a CPU): arguments, outputs, temporaries, aliasing."""
    state = jax.eval_shape(lambda: make_state(config, optimizer, 0))
    host = synthetic_batch(config, batch_size, num_images, args.prompt_length, seed=0)
    batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in host.items()}
    _, compile_s, memory = compiled_step(step_fn, state, batch)
    need = memory["argument_bytes"] + memory["output_bytes"] + memory["temp_bytes"] - memory["alias_bytes"]
    print(f"plan images={num_images} batch={batch_size}  arguments {memory['argument_bytes'] / 2**30:.1f} GiB  "
          f"temporaries {memory['temp_bytes'] / 2**30:.1f} GiB  total {need / 2**30:.1f} GiB  compile {compile_s:.0f} s")
    return {"images": num_images, "batch": batch_size, "compile_s": compile_s, "memory_analysis": memory,
            "total_bytes": need}


def compiled_step(step_fn, state, batch):
    start = time.perf_counter()
    compiled = step_fn.lower(state, batch).compile()
    memory = compiled.memory_analysis()
    mem = None if memory is None else {
        "argument_bytes": memory.argument_size_in_bytes, "output_bytes": memory.output_size_in_bytes,
        "temp_bytes": memory.temp_size_in_bytes, "alias_bytes": memory.alias_size_in_bytes}
    return compiled, time.perf_counter() - start, mem


def bench(config, parallel, step_fn, holder: dict, num_images: int, batch_size: int, args, rate: float) -> dict:
    batch = parallel.shard_batch(synthetic_batch(config, batch_size, num_images, args.prompt_length, seed=num_images))
    count = flops.count_flops(config, batch_size=batch_size, num_images=num_images,
                              prompt_length=args.prompt_length, lora=True, hand_head=True).train_step
    row = {"images": num_images, "batch": batch_size, "flops": count}
    try:
        compiled, compile_s, memory = compiled_step(step_fn, holder["state"], batch)
        holder.setdefault("compiled", {})[(num_images, batch_size)] = compiled
        row |= {"compile_s": compile_s, "memory_analysis": memory}

        def one_step():
            holder["state"], metrics = compiled(holder["state"], batch)
            return metrics["loss"]

        timing = time_calls(one_step, jax.block_until_ready, warmup=args.warmup, iters=args.iters,
                            desc=f"train {num_images} img b{batch_size}")
        loss = float(one_step())
        row |= {**timing, "samples_per_s": batch_size / timing["median_s"], "loss_finite": bool(np.isfinite(loss)),
                "tflops_per_s": count / timing["median_s"] / 1e12, "mfu": count / timing["median_s"] / (rate * 1e12),
                "process_peak_bytes": jax_peak_memory_bytes()}
        print(f"train images={num_images} batch={batch_size}  {1e3 * timing['median_s']:.0f} ms/step  "
              f"{row['samples_per_s']:.1f} samples/s  MFU {100 * row['mfu']:.1f} %  compile {compile_s:.0f} s")
    except Exception as error:  # XLA reports an allocation failure as a runtime error at compile or run time
        if "RESOURCE_EXHAUSTED" not in str(error) and "out of memory" not in str(error).lower():
            raise
        row |= {"oom": True, "error": str(error).splitlines()[0][:300]}
        print(f"train images={num_images} batch={batch_size}  out of memory")
    return row


def largest_batch(config, parallel, step_fn, holder, num_images: int, known: dict, args, rate: float) -> dict:
    """Fit the program's memory(batch) = fixed + per_sample * batch through two compiled sizes (`known`
    holds memory analyses already made), then run the largest batch predicted to fit."""
    limit = (jax.devices()[0].memory_stats() or {}).get("bytes_limit")
    probes = dict(known)
    for b in args.fit_probe:
        if len(probes) >= 2:
            break
        if b not in probes:
            batch = parallel.shard_batch(synthetic_batch(config, b, num_images, args.prompt_length, seed=b))
            probes[b] = compiled_step(step_fn, holder["state"], batch)[2]
    (b0, m0), (b1, m1) = sorted(probes.items())[:2]
    need = lambda m: m["argument_bytes"] + m["temp_bytes"] + m["output_bytes"] - m["alias_bytes"]
    per_sample = (need(m1) - need(m0)) / (b1 - b0)
    fixed = need(m0) - per_sample * b0
    predicted = int((0.97 * limit - fixed) // per_sample) if limit and per_sample > 0 else None
    result = {"images": num_images, "bytes_limit": limit, "probes": probes, "per_sample_bytes": per_sample,
              "fixed_bytes": fixed, "predicted_max_batch": predicted}
    if predicted:
        result["run"] = bench(config, parallel, step_fn, holder, num_images, predicted, args, rate)
    print(f"largest batch ({num_images} images): predicted {predicted}")
    return result


def trainer_loop(config, parallel, step_fn, holder, num_images: int, batch_size: int, args) -> dict:
    """The trainer's own loop (vla_jax.train.trainer.train): each step shards a host batch and fetches
    its metrics to the host (the loss check), here over a fixed pool of random batches whose random
    targets the model can only memorise, so the loss must fall. Times the three parts of a step."""
    pool = [synthetic_batch(config, batch_size, num_images, args.prompt_length, seed=1000 + i)
            for i in range(args.loop_pool)]
    compiled = holder.get("compiled", {}).get((num_images, batch_size))
    if compiled is None:
        compiled = step_fn.lower(holder["state"], parallel.shard_batch(pool[0])).compile()
    losses, shard_s, dispatch_s, fetch_s = [], [], [], []
    for step in tqdm(range(args.loop_steps), desc="trainer loop"):
        t0 = time.perf_counter()
        batch = parallel.shard_batch(pool[step % len(pool)])
        t1 = time.perf_counter()
        holder["state"], metrics = compiled(holder["state"], batch)
        t2 = time.perf_counter()
        losses.append(float(parallel.fetch(metrics)["loss"]))
        t3 = time.perf_counter()
        shard_s.append(t1 - t0), dispatch_s.append(t2 - t1), fetch_s.append(t3 - t2)
    median = lambda xs: float(np.median(xs[3:]))
    step_s = median([a + b + c for a, b, c in zip(shard_s, dispatch_s, fetch_s)])
    head, tail = float(np.mean(losses[:10])), float(np.mean(losses[-10:]))
    print(f"train loop images={num_images} batch={batch_size}  {1e3 * step_s:.0f} ms/step  loss {head:.3f} -> {tail:.3f}")
    return {"images": num_images, "batch": batch_size, "steps": args.loop_steps, "pool": args.loop_pool,
            "step_s": step_s, "samples_per_s": batch_size / step_s, "shard_s": median(shard_s),
            "dispatch_s": median(dispatch_s), "fetch_wait_s": median(fetch_s), "losses": losses,
            "loss_first10": head, "loss_last10": tail}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="paper")
    parser.add_argument("--images", type=int, nargs="*", default=[2, 4])
    parser.add_argument("--batch-size", type=int, default=6, help="per device")
    parser.add_argument("--prompt-length", type=int, default=32)
    parser.add_argument("--lora-rank", type=int, default=None, help="default: the size's own")
    parser.add_argument("--scan-layers", action="store_true")
    parser.add_argument("--remat-policy", default=None, help="a jax.checkpoint_policies name for the LLM layers")
    parser.add_argument("--attention", choices=("xla", "cudnn"), default=None, help="default: JAX's own choice")
    parser.add_argument("--vit-attention", choices=("xla", "cudnn"), default=None,
                        help="the ViTs' attention, default --attention's (cuDNN's flash backward rejects their 261 tokens)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--fit", type=int, nargs="*", default=[], help="image counts to find the largest batch for")
    parser.add_argument("--fit-probe", type=int, nargs="*", default=[12, 24])
    parser.add_argument("--loop-steps", type=int, default=0, help="run the trainer's loop this many steps")
    parser.add_argument("--loop-pool", type=int, default=8)
    parser.add_argument("--plan-only", action="store_true",
                        help="only XLA's memory plan of each step, compiled from shapes (no device memory used)")
    parser.add_argument("--compile-cache", default=None, help="directory of JAX's persistent compilation cache")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    if args.compile_cache:
        enable_compilation_cache(args.compile_cache)
    config = model_config(args.size, scan_layers=args.scan_layers, remat_policy=args.remat_policy,
                          lora_rank=args.lora_rank, attention=args.attention, vit_attention=args.vit_attention)
    parallel = DataParallel()
    optimizer = build_optimizer(OptimizerConfig(), total_steps=1000)
    if args.plan_only:
        step_fn = make_train_step(make_loss(config), optimizer, parallel)
        record = environment({"benchmark": "train_plan", "size": args.size, "prompt_length": args.prompt_length,
                              "scan_layers": args.scan_layers, "remat_policy": args.remat_policy,
                              "attention": args.attention, **jax_device_info()})
        batches = [args.batch_size * parallel.num_devices] + args.fit_probe
        record["plans"] = [memory_plan(config, step_fn, optimizer, n, b, args) for n in args.images for b in batches]
        write_json(args.out, record)
        return record
    rate = measured_matmul_tflops()
    start = time.perf_counter()
    holder = {"state": build_state(config, optimizer, parallel, seed=0)}
    build_s = time.perf_counter() - start
    print(f"train state built in {build_s:.1f} s")
    step_fn = make_train_step(make_loss(config), optimizer, parallel)
    per_device = args.batch_size
    global_batch = per_device * parallel.num_devices
    record = environment({"benchmark": "train", "size": args.size, "prompt_length": args.prompt_length,
                          "scan_layers": args.scan_layers, "remat_policy": args.remat_policy,
                          "attention": args.attention, "vit_attention": args.vit_attention, **jax_device_info(), "matmul_tflops": rate,
                          "state_build_s": build_s, "batch_per_device": per_device,
                          "trainable_params": int(sum(x.size for x in jax.tree.leaves(holder["state"].trainable))),
                          "frozen_params": int(sum(x.size for x in jax.tree.leaves(holder["state"].frozen)))})
    # The trainer loop runs right after the first image count, before any larger case can fail for
    # memory (a failed step may leave the donated state unusable).
    record["results"] = [bench(config, parallel, step_fn, holder, args.images[0], global_batch, args, rate)]
    record["trainer_loop"] = (trainer_loop(config, parallel, step_fn, holder, args.images[0], global_batch, args)
                              if args.loop_steps else None)
    record["results"] += [bench(config, parallel, step_fn, holder, n, global_batch, args, rate) for n in args.images[1:]]
    known = {n: {r["batch"]: r["memory_analysis"] for r in record["results"] if r["images"] == n and r.get("memory_analysis")}
             for n in args.fit}
    record["largest_batch"] = [largest_batch(config, parallel, step_fn, holder, n, known[n], args, rate) for n in args.fit]
    write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()
