"""Micro-measurements behind the inference path's layout choices, each on its own small program.

    python benchmarks/bench_levers.py --out levers.json

- `attention`: the LLM's attention at the VLA's 2-image shape (batch 1, 706 tokens, 32 heads of
  128, bf16), `depth` calls chained in one program, per call: the VLA's boolean mask (prefix causal,
  action block bidirectional), plain causal, no mask, the same mask computed as two calls (the
  prefix causal over itself; the action queries over every key) whose outputs are joined, and the
  same mask in `vla_jax.models.pallas_attention`'s kernel at each `--tilings` tiling (on the CPU
  through Pallas' interpreter). On a Hopper GPU also, for scale, JAX's own Mosaic-GPU flash kernel
  (`jax.experimental.pallas.ops.gpu.attention_mgpu`: TMA loads, warpgroup products, warp
  specialisation) plain causal at each `--mosaic-block-kv`, against cuDNN's causal at the same
  length: that kernel takes no VLA mask and lengths of whole 128-row tiles only, so both run at
  `tokens` rounded up to 128 (768 for 706), and its time says what a VLA-mask kernel built the
  same way could reach.
- `arguments`: host dispatch of one compiled call against the number of argument buffers it takes
  (a program that adds 1 to its first argument), so a per-buffer cost can be read off.
- `stacked`: `depth` chained [T, D] x [D, D] products with each kernel its own argument, against
  the same kernels as one stacked [depth, D, D] argument sliced inside the program (a copy per
  slice would show as time).
- `paired_vits`: the serving encoders alone (`--images` images, the model's dtype, cuDNN attention,
  FiLM), run one after the other (`vit.ViT`) against paired (`vla_jax.inference.paired_vits`: DINOv2
  zero-padded to SigLIP's width and tokens, the 23 shared blocks' products batched over both), and
  how far the two outputs differ.
Shapes shrink on the CPU so the script runs in the test suite.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import environment, jax_device_info, random_params, time_calls, write_json
from vla_jax.inference import predict as inference
from vla_jax.inference.paired_vits import TOWERS, Pairing, pair_vit_params, paired_features
from vla_jax.models import pallas_attention
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.masking import AttentionMask
from vla_jax.models.sizes import get_config
from vla_jax.models.vit import ViT


def attention_variants(t: int, actions: int, heads: int, head_dim: int, implementation: str | None,
                       tilings: list[pallas_attention.Tiling], interpret: bool):
    """name -> f(q, k, v) -> [1, t, heads, head_dim]; every variant but 'causal'/'none' is the VLA mask."""
    prefix = t - actions
    vla_mask = AttentionMask(jnp.ones((1, t), bool), actions)
    mask = vla_mask.dense()

    def attend(q, k, v, **kw):
        return jax.nn.dot_product_attention(q, k, v, implementation=implementation, **kw)

    def kernel(tiling):
        return lambda q, k, v: pallas_attention.vla_attention(q, k, v, vla_mask, tiling, interpret)

    return {
        "vla_mask": lambda q, k, v: attend(q, k, v, mask=mask),
        "causal": lambda q, k, v: attend(q, k, v, is_causal=True),
        "none": lambda q, k, v: attend(q, k, v),
        "split": lambda q, k, v: jnp.concatenate(
            [attend(q[:, :prefix], k[:, :prefix], v[:, :prefix], is_causal=True), attend(q[:, prefix:], k, v)], axis=1),
        **{f"pallas_{tiling_name(tiling)}": kernel(tiling) for tiling in tilings},
    }


def tiling_name(tiling: pallas_attention.Tiling) -> str:
    return f"{tiling.block_q}x{tiling.block_k}w{tiling.num_warps}s{tiling.num_stages}"


def parse_tiling(text: str) -> pallas_attention.Tiling:
    """'64x64w4s2' -> Tiling(64, 64, num_warps=4, num_stages=2)."""
    try:
        blocks, rest = text.split("w")
        block_q, block_k = blocks.split("x")
        warps, stages = rest.split("s")
        return pallas_attention.Tiling(int(block_q), int(block_k), int(warps), int(stages))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"--tilings: {text!r} is not of the form 64x64w4s2 ({error})") from None


def time_chained(name: str, fn, q, k, v, args, may_fail: bool) -> tuple[dict, np.ndarray | None]:
    """`args.depth` calls of fn(q, k, v) chained in one program: ({"per_call_us"}, the output); where
    may_fail, a kernel the GPU's compiler rejects (shared memory, registers, the CUDA version's
    limits) is a result, ({"error"}, None)."""
    def chained(q, k, v):
        for _ in range(args.depth):
            q = fn(q, k, v)
        return q
    try:
        compiled = jax.jit(chained).lower(q, k, v).compile()
    except Exception as error:
        if not may_fail:
            raise
        row = {"error": f"{type(error).__name__}: {str(error)[:400]}"}
        print(f"attention {name:9s} failed to compile: {row['error']}")
        return row, None
    timing = time_calls(lambda: compiled(q, k, v), jax.block_until_ready, warmup=3, iters=args.iters, desc=name)
    return {"per_call_us": 1e6 * timing["median_s"] / args.depth}, np.asarray(compiled(q, k, v), np.float32)


def bench_attention(args, on_cpu: bool) -> dict:
    t, actions, heads, e = (64, 16, 4, 32) if on_cpu else (args.tokens, args.action_tokens, 32, 128)
    implementation = None if on_cpu else "cudnn"
    tilings = [pallas_attention.Tiling(16, 32, 4, 2)] if on_cpu else args.tilings
    keys = jax.random.split(jax.random.key(0), 3)
    q, k, v = (jax.random.normal(key, (1, t, heads, e), jnp.bfloat16) for key in keys)
    variants = attention_variants(t, actions, heads, e, implementation, tilings, interpret=on_cpu)
    reference = None
    rows = {}
    for name, fn in variants.items():
        rows[name], out = time_chained(name, fn, q, k, v, args, may_fail=name.startswith("pallas_"))
        if out is None:
            continue
        if name == "vla_mask":
            reference = out
        rows[name]["max_abs_diff_to_vla_mask"] = error = (
            None if name in ("causal", "none") else float(np.max(np.abs(out - reference))))
        print(f"attention {name:9s} {rows[name]['per_call_us']:8.1f} us/call  diff {error}")
    record = {"tokens": t, "action_tokens": actions, "heads": heads, "head_dim": e, "depth": args.depth,
              "implementation": implementation, "variants": rows}
    if not on_cpu and jax.devices()[0].device_kind.startswith("NVIDIA H"):
        record["mosaic_causal"] = bench_mosaic_causal(args, heads, e)
    return record


def bench_mosaic_causal(args, heads: int, e: int) -> dict:
    """JAX's Mosaic-GPU flash kernel, plain causal, against cuDNN's causal at the same length
    (`tokens` rounded up to whole 128-row tiles), `depth` calls chained, per call."""
    t = -(-args.tokens // 128) * 128
    try:
        from jax.experimental.pallas.ops.gpu import attention_mgpu  # Hopper only: needs the CUDA runtime
    except ImportError as error:
        print(f"attention mosaic kernel unavailable: {error}")
        return {"tokens": t, "error": f"{type(error).__name__}: {error}"}
    keys = jax.random.split(jax.random.key(1), 3)
    q, k, v = (jax.random.normal(key, (1, t, heads, e), jnp.bfloat16) for key in keys)

    def mosaic(block_kv):  # the config is built while tracing, so a changed API is a recorded result
        return lambda q, k, v: attention_mgpu.attention(q, k, v, attention_mgpu.TuningConfig(
            block_q=64, block_kv=block_kv, max_concurrent_steps=2, causal=True))

    variants = {"cudnn_causal": lambda q, k, v: jax.nn.dot_product_attention(q, k, v, is_causal=True,
                                                                             implementation="cudnn"),
                **{f"mosaic_kv{block_kv}": mosaic(block_kv) for block_kv in args.mosaic_block_kv}}
    rows, reference = {}, None
    for name, fn in variants.items():
        rows[name], out = time_chained(name, fn, q, k, v, args, may_fail=name != "cudnn_causal")
        if out is None:
            continue
        reference = out if reference is None else reference
        rows[name]["max_abs_diff_to_cudnn_causal"] = error = float(np.max(np.abs(out - reference)))
        print(f"attention {name:9s} ({t} tokens) {rows[name]['per_call_us']:8.1f} us/call  diff {error}")
    return {"tokens": t, "variants": rows}


def bench_arguments(args) -> dict:
    rows = {}
    for n in args.argument_counts:
        buffers = [jnp.full((16,), i, jnp.float32) for i in range(n)]
        compiled = jax.jit(lambda *xs: xs[0] + 1).lower(*buffers).compile()
        timing = time_calls(lambda: compiled(*buffers), jax.block_until_ready, warmup=10, iters=args.iters * 4,
                            desc=f"{n} args")
        rows[n] = 1e6 * timing["median_s"]
        print(f"arguments {n:5d}  {rows[n]:8.1f} us/call")
    counts = sorted(rows)
    slope = (rows[counts[-1]] - rows[counts[0]]) / (counts[-1] - counts[0])
    print(f"arguments: {slope:.2f} us per extra buffer")
    return {"us_per_call": rows, "us_per_buffer": slope}


def bench_stacked(args, on_cpu: bool) -> dict:
    t, d = (64, 128) if on_cpu else (args.tokens, 4096)
    keys = jax.random.split(jax.random.key(1), args.depth + 1)
    kernels = [jax.random.normal(key, (d, d), jnp.bfloat16) * (d ** -0.5) for key in keys[1:]]
    stacked = jnp.stack(kernels)
    x = jax.random.normal(keys[0], (t, d), jnp.bfloat16)

    def chain(x, ws):
        for i in range(args.depth):
            x = x @ ws[i]
        return x

    rows, outputs = {}, {}
    for name, operand, options in (("separate", kernels, None), ("stacked", stacked, None),
                                   ("stacked+dynamic_slice_fusion", stacked,
                                    None if on_cpu else {"xla_gpu_enable_dynamic_slice_fusion": True})):
        compiled = jax.jit(chain, compiler_options=options).lower(x, operand).compile()
        timing = time_calls(lambda: compiled(x, operand), jax.block_until_ready, warmup=3, iters=args.iters, desc=name)
        outputs[name] = np.asarray(compiled(x, operand), np.float32)
        rows[name] = {"ms": 1e3 * timing["median_s"],
                      "max_abs_diff_to_separate": float(np.max(np.abs(outputs[name] - outputs["separate"])))}
        print(f"stacked {name:30s} {rows[name]['ms']:8.3f} ms")
    return {"tokens": t, "width": d, "depth": args.depth, "variants": rows}


def bench_paired_vits(args, on_cpu: bool) -> dict:
    """The serving encoders (`inference.inference_config`'s ViTs, random weights and FiLM
    modulations, `--images` images) run one after the other (`vit.ViT`) against paired
    (`paired_vits`), each as its own compiled program; `paper` size on a GPU, `tiny` on the CPU."""
    config = get_config("tiny" if on_cpu else "paper")
    serving = inference.inference_config(config)
    implementation = None if on_cpu else "cudnn"
    vits = {name: dataclasses.replace(getattr(serving, name), attention=implementation) for name in TOWERS}
    dtype = jnp.dtype(config.dtype)
    pairing = Pairing(tuple(vits[name] for name in TOWERS))
    ks = jax.random.split(jax.random.key(2), 3)
    pixels = jax.random.normal(ks[0], (args.images, config.image_size, config.image_size, 3), jnp.float32)
    modulations = {name: (0.1 * jax.random.normal(k, (args.images, c.depth, 2, c.width), jnp.float32)).astype(dtype)
                   for (name, c), k in zip(vits.items(), ks[1:])}
    models = {name: ViT(c, LoRAConfig(rank=0), use_film=True, dtype=dtype) for name, c in vits.items()}
    trees = {name: random_params(jax.eval_shape(lambda m=m, name=name: m.init(
        jax.random.key(0), pixels, modulations=modulations[name]))["params"], seed=i + 1, dtype=dtype)
        for i, (name, m) in enumerate(models.items())}

    def separate(trees, pixels, modulations):
        return {name: m.apply({"params": trees[name]}, pixels, modulations=modulations[name]) for name, m in models.items()}

    def paired(tree, pixels, modulations):
        return paired_features(tree, {name: pixels for name in TOWERS}, modulations, pairing=pairing, dtype=dtype)

    rows, outputs = {}, {}
    for name, fn, tree in (("separate", separate, trees), ("paired", paired, pair_vit_params(trees, pairing))):
        compiled = jax.jit(fn, compiler_options=None if on_cpu else inference.GPU_COMPILER_OPTIONS).lower(
            tree, pixels, modulations).compile()
        timing = time_calls(lambda: compiled(tree, pixels, modulations), jax.block_until_ready, warmup=3,
                            iters=args.iters, desc=name)
        outputs[name] = {k: np.asarray(v, np.float32) for k, v in compiled(tree, pixels, modulations).items()}
        rows[name] = {"ms": 1e3 * timing["median_s"]}
    for tower in TOWERS:
        ref = outputs["separate"][tower]
        rows["paired"][f"{tower}_max_abs_diff"] = float(np.max(np.abs(outputs["paired"][tower] - ref)))
        rows["paired"][f"{tower}_max_abs"] = float(np.max(np.abs(ref)))
    for name, row in rows.items():
        print(f"paired_vits {name:9s} {row['ms']:8.3f} ms  {row}")
    return {"images": args.images, "width": pairing.width, "mlp_dim": pairing.mlp_dim, "tokens": pairing.tokens,
            "blocks": pairing.blocks, "dtype": dtype.name, "implementation": implementation, "variants": rows}


LEVERS = {"attention": bench_attention, "arguments": lambda args, on_cpu: bench_arguments(args),
          "stacked": bench_stacked, "paired_vits": bench_paired_vits}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokens", type=int, default=706, help="the LLM sequence at 2 images and a 32-token prompt")
    parser.add_argument("--action-tokens", type=int, default=160)
    parser.add_argument("--depth", type=int, default=32)
    parser.add_argument("--tilings", type=parse_tiling, nargs="*",
                        default=[parse_tiling(x) for x in ("64x64w4s2", "128x64w8s2", "128x128w8s2", "64x128w4s3")],
                        help="attention: the Pallas kernel's tilings on the GPU (block_q x block_k, warps, stages)")
    parser.add_argument("--mosaic-block-kv", type=int, nargs="*", default=[64, 128],
                        help="attention on a Hopper GPU: the Mosaic-GPU kernel's key/value tile sizes")
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--argument-counts", type=int, nargs="*", default=[1, 64, 256, 512, 1024])
    parser.add_argument("--images", type=int, default=2, help="paired_vits: images per call")
    parser.add_argument("--levers", nargs="*", choices=list(LEVERS), default=list(LEVERS))
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    on_cpu = jax.default_backend() == "cpu"
    start = time.perf_counter()
    record = environment({"benchmark": "levers", **jax_device_info()})
    for name in args.levers:
        record[name] = LEVERS[name](args, on_cpu)
    record["seconds"] = time.perf_counter() - start
    write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()
