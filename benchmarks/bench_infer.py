"""Inference latency of the whole predict path at batch 1, against the card's FLOP floor.

    python benchmarks/bench_infer.py --size paper --images 1 2 4 --out infer.json

For each image count: random bf16 weights (LoRA merged), a uint8 observation on the host, and
`vla_jax.inference.predict.Predict`'s compiled programs (the prompt's FiLM modulations, pixel
normalisation, SigLIP, DINOv2, projector, LLaMA, action head, codec decode); the timed call goes
from host numpy to a host numpy [1, K, 23] chunk, with the same prompt every call (as in an
episode: the modulations are computed once). Also timed: the same with a prompt that changes every
call ("predict_new_prompt", the modulations computed each time) and on inputs already on the
device ("device"), which separates the transfers from the model; and, unprofiled, where a call's
host time goes ("host_split": each program's dispatch, the call until it returns, the wait for the
chunk). The floor is the call's matmul FLOPs (vla_jax.models.flops,
counted on the serving config the call runs) over the card's bf16 matmul rate measured in the same
run (bf16 outputs, as the model's products; the rate with float32 outputs cast afterwards is
recorded beside it).
"""

from __future__ import annotations

import argparse
import collections
import copy
import dataclasses
import itertools
import statistics
import time

import jax
import numpy as np

from benchmarks.harness import (enable_compilation_cache, environment, jax_device_info, jax_peak_memory_bytes,
                                measured_matmul_tflops, random_params, time_calls, write_json)
from vla_jax.actions.codec import ActionCodec, fit_pca
from vla_jax.actions.normalize import NormStats
from vla_jax.inference import predict as inference
from vla_jax.models import flops, vla
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.sizes import get_config


def synthetic_codec(action_dim: int, seed: int = 0) -> ActionCodec:
    """A compact codec with statistics of random data (speed does not depend on their values)."""
    rng = np.random.default_rng(seed)
    pca = fit_pca(rng.normal(size=(512, 16)), n_components=action_dim - 6)
    stats = NormStats.compute(rng.normal(size=(512, action_dim)))
    return ActionCodec("compact", "bounds", False, stats, pca)


def synthetic_observation(config: vla.VLAConfig, num_images: int, prompt_length: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    r, h = config.image_size, config.proprio_history
    proprio = rng.normal(size=(1, h, 23)).astype(np.float32)
    proprio[..., 3:7] /= np.linalg.norm(proprio[..., 3:7], axis=-1, keepdims=True)
    return {"images": rng.integers(0, 256, (1, num_images, r, r, 3), dtype=np.uint8),
            "tokens": rng.integers(3, config.llm.vocab_size, (1, prompt_length), dtype=np.int32),
            "token_mask": np.ones((1, prompt_length), bool), "proprio": proprio}


def model_config(size: str, *, scan_layers: bool = False, remat_policy: str | None = None,
                 lora_rank: int | None = None, attention: str | None = None,
                 vit_attention: str | None = None) -> vla.VLAConfig:
    """The named size with the performance choices of a benchmark run (None: the size's own;
    `vit_attention` None: the same as the LLM's `attention`)."""
    vit_attention = vit_attention or attention
    config = get_config(size) if lora_rank is None else get_config(size, lora=LoRAConfig(rank=lora_rank))
    llm = dataclasses.replace(config.llm, scan_layers=scan_layers, remat_policy=remat_policy, attention=attention)
    return dataclasses.replace(config, llm=llm, siglip=dataclasses.replace(config.siglip, attention=vit_attention),
                               dino=dataclasses.replace(config.dino, attention=vit_attention))


def build_params(config: vla.VLAConfig, seed: int) -> tuple[dict, float]:
    """Random inference parameters (bf16 at the paper size, LoRA merged) and the seconds it took."""
    start = time.perf_counter()
    abstract = jax.eval_shape(lambda: vla.init(jax.random.key(0), config))
    params = inference.inference_params(random_params(abstract, seed, dtype=config.dtype), config)
    jax.block_until_ready(params)
    return params, time.perf_counter() - start


def host_split(compiled: inference.Predict, params: dict, observation: dict, iters: int) -> dict:
    """Where a call's host time goes, unprofiled: median seconds over `iters` calls of each
    program's dispatch until it returns (asynchronously; the GPU starts inside the first one's, and
    a program the call skips counts 0), of the whole call until it returns the unready chunk, and
    of the wait for the chunk after that. The programs are `compiled`'s own, wrapped by a clock."""
    spent: dict[str, float] = {}

    def clocked(stage, program):
        def call(*args):
            start = time.perf_counter()
            out = program(*args)
            spent[stage] = spent.get(stage, 0.0) + time.perf_counter() - start
            return out
        return call

    timed = copy.copy(compiled)
    timed.programs = {stage: clocked(stage, program) for stage, program in compiled.programs.items()}
    samples = collections.defaultdict(list)
    for _ in range(iters):
        spent.clear()
        start = time.perf_counter()
        chunk = timed(params, observation)
        returned = time.perf_counter()
        np.asarray(chunk)
        samples["wait_s"].append(time.perf_counter() - returned)
        samples["call_returns_s"].append(returned - start)
        for stage in compiled.programs:
            samples[f"{stage}_dispatch_s"].append(spent.get(stage, 0.0))
    return {key: statistics.median(values) for key, values in samples.items()}


def bench(config: vla.VLAConfig, params: dict, predict, num_images: int, args, rate_tflops: float,
          variant: str | None = None) -> dict:
    """One image count's row; `variant` (a --variant name) labels the printout and skips the profile."""
    label = f"{variant} " if variant else ""
    observation = synthetic_observation(config, num_images, args.prompt_length, seed=num_images)
    start = time.perf_counter()
    compiled = predict.compile(params, observation)
    compile_s = time.perf_counter() - start
    host = time_calls(lambda: np.asarray(compiled(params, observation)), lambda _: None,
                      warmup=args.warmup, iters=args.iters, desc=f"predict {num_images} img")
    # A prompt that changes every call: the FiLM modulations are computed in every call then.
    other = synthetic_observation(config, num_images, args.prompt_length, seed=num_images + 100)["tokens"]
    prompts = itertools.cycle([observation, {**observation, "tokens": other}])
    new_prompt = time_calls(lambda: np.asarray(compiled(params, next(prompts))), lambda _: None,
                            warmup=args.warmup, iters=args.iters, desc=f"new prompts {num_images} img")
    on_device = jax.device_put(observation)
    device = time_calls(lambda: compiled(params, on_device), jax.block_until_ready,
                        warmup=args.warmup, iters=args.iters, desc=f"device {num_images} img")
    split = {"host_inputs": host_split(compiled, params, observation, args.iters),
             "device_inputs": host_split(compiled, params, on_device, args.iters)}
    chunks = agreement_chunks(compiled, params, observation, synthetic_observation(
        config, num_images, args.prompt_length, seed=num_images + 200))
    out = chunks[0]  # this observation's chunk
    products = flops.matmuls(inference.inference_config(config), batch_size=1, num_images=num_images,
                             prompt_length=args.prompt_length, lora=False, hand_head=False)
    count = sum(op.forward for op in products)
    by_stage = collections.Counter()
    for op in products:  # "dino/blocks_0/qkv" -> "dino": the model's modules, as trace_summary --hlo names them
        by_stage[op.name.split("/")[0]] += op.forward
    floor_s = count / (rate_tflops * 1e12)
    row = {"images": num_images, "batch": 1, "compile_s": compile_s, "predict": host, "device": device,
           "predict_new_prompt": new_prompt, "host_split": split,
           "output_shape": list(out.shape), "output_finite": bool(np.isfinite(out).all()), "chunks": chunks,
           "flops": count,
           "flops_by_stage": dict(by_stage),
           "floor_s": floor_s, "ratio_to_floor": host["median_s"] / floor_s,
           "device_ratio_to_floor": device["median_s"] / floor_s,
           "tflops_per_s": count / host["median_s"] / 1e12}
    print(f"infer {label}images={num_images}  predict {1e3 * host['median_s']:.2f} ms  device {1e3 * device['median_s']:.2f} ms  "
          f"new prompt each call {1e3 * new_prompt['median_s']:.2f} ms  "
          f"floor {1e3 * floor_s:.2f} ms  ratio {row['ratio_to_floor']:.2f}  compile {compile_s:.0f} s")
    for inputs, parts in split.items():
        print(f"infer {label}images={num_images}  host split, {inputs}: "
              + "  ".join(f"{key[:-2]} {1e3 * value:.3f} ms" for key, value in parts.items()))
    if args.profile and num_images == args.profile_images and variant is None:
        jax.profiler.start_trace(args.profile, create_perfetto_trace=True)
        for _ in range(3):
            jax.block_until_ready(compiled(params, on_device))
        jax.profiler.stop_trace()
    return row


def agreement_chunks(compiled: inference.Predict, params: dict, first: dict, second: dict) -> np.ndarray:
    """Chunks of two observations, alternated four times and dispatched back to back with every
    output held until all are done: a variant whose runtime reuses or remaps buffers (the command
    buffer update modes) must still give the base program's chunks."""
    outs = [compiled(params, observation) for observation in (first, second) * 4]
    return np.stack([np.asarray(out) for out in outs])


def agreement(chunks: np.ndarray, base: np.ndarray) -> dict:
    """How far a variant's `agreement_chunks` are from the base program's, absolute and relative to
    the base's largest magnitude (different kernels round bf16 differently; a broken buffer does not
    stay near)."""
    diff = float(np.max(np.abs(chunks - base)))
    return {"max_abs_diff_from_base": diff, "max_rel_diff_from_base": diff / max(float(np.max(np.abs(base))), 1e-12)}


def parse_variant(text: str) -> tuple[str, dict]:
    """'name=key:value,key:value' -> (name, {key: value}); values true/false/ints/floats typed."""
    name, _, spec = text.partition("=")
    if not name or not spec:
        raise ValueError(f"--variant {text!r}: expected NAME=KEY:VALUE[,KEY:VALUE]")
    options = {}
    for item in spec.split(","):
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"--variant {text!r}: option {item!r} is not KEY:VALUE")
        lowered = value.lower()
        options[key] = (lowered == "true" if lowered in ("true", "false")
                        else int(value) if value.lstrip("-").isdigit() else value)
    return name, options


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="paper")
    parser.add_argument("--images", type=int, nargs="*", default=[1, 2, 4])
    parser.add_argument("--prompt-length", type=int, default=32)
    parser.add_argument("--lora-rank", type=int, default=None, help="default: the size's own")
    parser.add_argument("--scan-layers", action="store_true", help="lax.scan over stacked LLM layers (default: unrolled)")
    parser.add_argument("--attention", choices=("xla", "cudnn"), default=None, help="default: JAX's own choice")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--profile", default=None, help="directory for a jax.profiler trace of 3 calls")
    parser.add_argument("--profile-images", type=int, default=2)
    parser.add_argument("--compile-cache", default=None, help="directory of JAX's persistent compilation cache")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=KEY:VALUE[,KEY:VALUE]",
                        help="also time the program compiled with these XLA options (repeatable), e.g. "
                             "concurrent=xla_gpu_graph_enable_concurrent_region:true")
    parser.add_argument("--variant-images", type=int, nargs="*", default=None,
                        help="the image counts the variants are timed at (default: --images)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    if args.compile_cache:
        enable_compilation_cache(args.compile_cache)
    config = model_config(args.size, scan_layers=args.scan_layers, lora_rank=args.lora_rank,
                          attention=args.attention)
    rate = measured_matmul_tflops()
    rate_float32_output = measured_matmul_tflops(float32_output=True)
    print(f"bf16 matmul rate {rate:.0f} TFLOP/s ({rate_float32_output:.0f} with float32 outputs)")
    params, build_s = build_params(config, seed=0)
    print(f"parameters built in {build_s:.1f} s: buffers per program "
          f"{ {stage: len(jax.tree.leaves(tree)) for stage, tree in params.items()} }")
    predict = inference.Predict(config, synthetic_codec(config.action_dim))
    record = environment({"benchmark": "infer", "size": args.size, "prompt_length": args.prompt_length,
                          "scan_layers": args.scan_layers, "attention": args.attention, **jax_device_info(),
                          "profile_images": args.profile_images if args.profile else None,
                          "matmul_tflops": rate, "matmul_tflops_float32_output": rate_float32_output,
                          "param_build_s": build_s,
                          "params": inference.serving_param_count(params),
                          "argument_buffers": {stage: len(jax.tree.leaves(tree)) for stage, tree in params.items()}})
    record["results"] = []
    base_chunks = {}
    for n in args.images:
        try:
            record["results"].append(bench(config, params, predict, n, args, rate))
        except Exception as error:  # cuDNN rejects some shapes at compile time; measure XLA's then
            if config.llm.attention != "cudnn":
                raise
            print(f"cudnn attention failed ({str(error).splitlines()[0][:200]}); falling back to xla")
            record["attention_fallback"] = str(error)[:500]
            config = model_config(args.size, scan_layers=args.scan_layers, lora_rank=args.lora_rank, attention="xla")
            predict = inference.Predict(config, synthetic_codec(config.action_dim))
            record["results"].append(bench(config, params, predict, n, args, rate))
        base_chunks[n] = record["results"][-1].pop("chunks")
    for name, options in map(parse_variant, args.variant):
        for n in args.images if args.variant_images is None else args.variant_images:
            try:
                row = bench(config, params, inference.Predict(config, synthetic_codec(config.action_dim), options),
                            n, args, rate, variant=name)
                chunks = row.pop("chunks")
                if n in base_chunks:
                    row.update(agreement(chunks, base_chunks[n]))
                    print(f"infer variant {name} images={n}  max difference from the base program's chunks "
                          f"{row['max_abs_diff_from_base']:.3g} ({row['max_rel_diff_from_base']:.2%} of their largest)")
            except Exception as error:  # an option this XLA does not know, or a compile failure
                row = {"images": n, "error": str(error)[:500]}
                print(f"infer variant {name} failed: {str(error).splitlines()[0][:200]}")
            record["results"].append({"variant": name, "compiler_options": options, **row})
    record["peak_memory_bytes"] = jax_peak_memory_bytes()
    write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()
