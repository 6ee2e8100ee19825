"""Micro-measurements behind the inference path's layout choices, each on its own small program.

    python benchmarks/bench_levers.py --out levers.json

- `attention`: the LLM's attention at the VLA's 2-image shape (batch 1, 695 tokens, 32 heads of
  128, bf16), `depth` calls chained in one program, per call: the VLA's boolean mask (prefix causal,
  action block bidirectional), plain causal, no mask, and the same mask computed as two calls (the
  prefix causal over itself; the action queries over every key) whose outputs are joined.
- `arguments`: host dispatch of one compiled call against the number of argument buffers it takes
  (a program that adds 1 to its first argument), so a per-buffer cost can be read off.
- `stacked`: `depth` chained [T, D] x [D, D] products with each kernel its own argument, against
  the same kernels as one stacked [depth, D, D] argument sliced inside the program (a copy per
  slice would show as time).
- `paired_vits`: the two ViT encoders' blocks at the serving shape (`--images` images, bf16,
  cuDNN attention, FiLM), run one after the other against "paired": DINOv2 zero-padded to
  SigLIP's width (1152, heads of 72, MLP 4352) and SigLIP's 256 tokens to DINOv2's 261 (masked as
  keys), so each of DINOv2's 23 blocks runs as one batched product beside SigLIP's, then SigLIP's
  last 3 blocks alone. The small ViT products leave most of an H100's SMs idle; two at once might
  not. The outputs must agree (zero padding is exact up to rounding).
Shapes shrink on the CPU so the script runs in the test suite.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import environment, jax_device_info, time_calls, write_json
from vla_jax.models.inference import GPU_COMPILER_OPTIONS


def attention_variants(t: int, actions: int, heads: int, head_dim: int, implementation: str | None):
    """name -> f(q, k, v) -> [1, t, heads, head_dim]; every variant but 'causal'/'none' is the VLA mask."""
    prefix = t - actions
    index = np.arange(t)
    mask = jnp.asarray((index[None, :] <= index[:, None]) | (index >= prefix)[:, None])[None, None]

    def attend(q, k, v, **kw):
        return jax.nn.dot_product_attention(q, k, v, implementation=implementation, **kw)

    return {
        "vla_mask": lambda q, k, v: attend(q, k, v, mask=mask),
        "causal": lambda q, k, v: attend(q, k, v, is_causal=True),
        "none": lambda q, k, v: attend(q, k, v),
        "split": lambda q, k, v: jnp.concatenate(
            [attend(q[:, :prefix], k[:, :prefix], v[:, :prefix], is_causal=True), attend(q[:, prefix:], k, v)], axis=1),
    }


def bench_attention(args, on_cpu: bool) -> dict:
    t, actions, heads, e = (64, 16, 4, 32) if on_cpu else (args.tokens, args.action_tokens, 32, 128)
    implementation = None if on_cpu else "cudnn"
    keys = jax.random.split(jax.random.key(0), 3)
    q, k, v = (jax.random.normal(key, (1, t, heads, e), jnp.bfloat16) for key in keys)
    variants = attention_variants(t, actions, heads, e, implementation)
    reference = None
    rows = {}
    for name, fn in variants.items():
        def chained(q, k, v, fn=fn):
            for _ in range(args.depth):
                q = fn(q, k, v)
            return q
        compiled = jax.jit(chained).lower(q, k, v).compile()
        timing = time_calls(lambda: compiled(q, k, v), jax.block_until_ready, warmup=3, iters=args.iters, desc=name)
        out = np.asarray(compiled(q, k, v), np.float32)
        if name == "vla_mask":
            reference = out
        error = None if name in ("causal", "none") else float(np.max(np.abs(out - reference)))
        rows[name] = {"per_call_us": 1e6 * timing["median_s"] / args.depth, "max_abs_diff_to_vla_mask": error}
        print(f"attention {name:9s} {rows[name]['per_call_us']:8.1f} us/call  diff {error}")
    return {"tokens": t, "action_tokens": actions, "heads": heads, "head_dim": e, "depth": args.depth,
            "implementation": implementation, "variants": rows}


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


def _tower(key, depth: int, width: int, mlp: int, layer_scale: bool) -> dict:
    """Random bf16 weights for `depth` ViT blocks, each leaf stacked [depth, ...]."""
    shapes = {"ln1": (width,), "qkv": (width, 3 * width), "qkv_b": (3 * width,), "proj": (width, width),
              "proj_b": (width,), "ls1": (width,), "ln2": (width,), "fc1": (width, mlp), "fc1_b": (mlp,),
              "fc2": (mlp, width), "fc2_b": (width,), "ls2": (width,)}
    keys = jax.random.split(key, len(shapes))
    # Matrices at fan-in scale, so every block changes its input by O(1) and an error shows.
    tree = {name: (shape[0] ** -0.5 if len(shape) == 2 else 0.02) * jax.random.normal(k, (depth,) + shape, jnp.float32)
            for (name, shape), k in zip(shapes.items(), keys)}
    for name in ("ln1", "ln2"):
        tree[name] = 1.0 + tree[name]
    for name in ("ls1", "ls2"):
        tree[name] = 1.0 + (tree[name] if layer_scale else 0.0 * tree[name])
    return jax.tree.map(lambda x: x.astype(jnp.bfloat16), tree)


def _pad_tower(tree: dict, heads: int, width: int, mlp: int) -> dict:
    """A tower's weights zero-padded to `width` (each head's dims widened alike) and `mlp` units.
    Zero rows/columns keep the padded activations at zero, so the real ones are unchanged; the
    query columns are rescaled for the wider heads' attention scale."""
    d = tree["proj"].shape[-1]
    hd, hd_to = d // heads, width // heads

    def heads_axis(x, axis, parts):  # [.., parts * heads * hd, ..] -> [.., parts * heads * hd_to, ..]
        shape = x.shape[:axis] + (parts, heads, hd) + x.shape[axis + 1:]
        pad = [(0, 0)] * (axis + 2) + [(0, hd_to - hd)] + [(0, 0)] * (x.ndim - axis - 1)
        return jnp.pad(x.reshape(shape), pad).reshape(x.shape[:axis] + (parts * heads * hd_to,) + x.shape[axis + 1:])

    def end(x, axis, size):
        return jnp.pad(x, [(0, size - x.shape[a] if a == axis else 0) for a in range(x.ndim)])

    out = {name: end(tree[name], 1, width) for name in ("ln1", "proj_b", "ls1", "ln2", "fc2_b", "ls2")}
    # Attention scales scores by 1 / sqrt(head dim): queries grow by sqrt(hd_to / hd) to keep the real one.
    q_scale = jnp.asarray(np.repeat([np.sqrt(hd_to / hd), 1.0, 1.0], d), tree["qkv"].dtype)
    out["qkv"] = heads_axis(end(tree["qkv"] * q_scale, 1, width), 2, 3)
    out["qkv_b"] = heads_axis(tree["qkv_b"] * q_scale, 1, 3)
    out["proj"] = end(heads_axis(tree["proj"], 1, 1), 2, width)
    out["fc1"] = end(end(tree["fc1"], 1, width), 2, mlp)
    out["fc1_b"] = end(tree["fc1_b"], 1, mlp)
    out["fc2"] = end(end(tree["fc2"], 1, mlp), 2, width)
    return out


def _blocks(x, blocks: list, modulation, *, heads: int, widths, lengths, tanh_gelu, implementation):
    """ViT blocks over G towers at once: x [G, B, T, D]; `blocks` one tree per block, each leaf
    [G, ...] and its own argument (a slice of a stacked argument would be a copy);
    modulation [G, depth, B, 2, D]; `widths` [G] the real widths (LayerNorm statistics over those
    only: the padded entries are zero), `lengths` [G] the real tokens (keys beyond are masked),
    `tanh_gelu` [G] each tower's GELU."""
    g, b, t, d = x.shape
    n = jnp.asarray(widths, jnp.float32)[:, None, None, None]
    seq = None if lengths is None else jnp.repeat(jnp.asarray(lengths, jnp.int32), b)
    tanh = jnp.asarray(tanh_gelu)[:, None, None, None]

    def norm(x, scale):
        x32 = x.astype(jnp.float32)
        mean = jnp.sum(x32, -1, keepdims=True) / n
        var = jnp.sum(x32 * x32, -1, keepdims=True) / n - mean * mean
        return ((x32 - mean) * jax.lax.rsqrt(var + 1e-6) * scale[:, None, None, :]).astype(x.dtype)

    def dense(x, w, bias):
        return jnp.einsum("gbtd,gde->gbte", x, w) + bias[:, None, None, :]

    for i, w in enumerate(blocks):
        qkv = dense(norm(x, w["ln1"]), w["qkv"], w["qkv_b"]).reshape(g * b, t, 3, heads, d // heads)
        attended = jax.nn.dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], key_value_seq_lengths=seq,
                                                implementation=implementation)
        x = x + dense(attended.reshape(g, b, t, d), w["proj"], w["proj_b"]) * w["ls1"][:, None, None, :]
        gamma, beta = modulation[:, i, :, 0][:, :, None, :], modulation[:, i, :, 1][:, :, None, :]
        x = x * (1 + gamma) + beta
        h = dense(norm(x, w["ln2"]), w["fc1"], w["fc1_b"])
        h = jnp.where(tanh, jax.nn.gelu(h, approximate=True), 0.5 * h * (1 + jax.lax.erf(h * np.float32(0.5 ** 0.5).astype(h.dtype))))
        x = x + dense(h, w["fc2"], w["fc2_b"]) * w["ls2"][:, None, None, :]
    return x


def bench_paired_vits(args, on_cpu: bool) -> dict:
    # (width, heads, mlp, tokens, blocks): SigLIP So400m (MLP as served, 4352) and DINOv2-L-reg4.
    (sw, heads, sm, st, sd), (dw, _, dm, dt, dd) = (((64, 2, 128, 16, 3), (48, 2, 96, 21, 2)) if on_cpu else
                                                    ((1152, 16, 4352, 256, 26), (1024, 16, 4096, 261, 23)))
    implementation = None if on_cpu else "cudnn"
    b = args.images
    ks = jax.random.split(jax.random.key(2), 6)
    siglip, dino = _tower(ks[0], sd, sw, sm, False), _tower(ks[1], dd, dw, dm, True)
    xs = jax.random.normal(ks[2], (1, b, st, sw), jnp.bfloat16)
    xd = jax.random.normal(ks[3], (1, b, dt, dw), jnp.bfloat16)
    ms = 0.1 * jax.random.normal(ks[4], (1, sd, b, 2, sw), jnp.bfloat16)
    md = 0.1 * jax.random.normal(ks[5], (1, dd, b, 2, dw), jnp.bfloat16)
    def per_block(tree, blocks):  # [G, depth, ...] leaves -> one [G, ...] tree per block, outside the program
        return [jax.tree.map(lambda x: x[:, i], tree) for i in blocks]

    one = {name: per_block(jax.tree.map(lambda x: x[None], tree), range(depth))
           for name, tree, depth in (("siglip", siglip, sd), ("dino", dino, dd))}
    common = dict(heads=heads, implementation=implementation)

    def separate(w, xs, xd, ms, md):
        s = _blocks(xs, w["siglip"], ms, widths=[sw], lengths=None, tanh_gelu=[True], **common)
        d = _blocks(xd, w["dino"], md, widths=[dw], lengths=None, tanh_gelu=[False], **common)
        return s[0], d[0]

    padded = _pad_tower(dino, heads, sw, sm)
    head = per_block(jax.tree.map(lambda s, p: jnp.stack([s[:dd], p]), siglip, padded), range(dd))
    tail = per_block(jax.tree.map(lambda s: s[None], siglip), range(dd, sd))

    def paired(w, xs, xd, ms, md):
        x = jnp.concatenate([jnp.pad(xs, ((0, 0), (0, 0), (0, dt - st), (0, 0))),
                             jnp.pad(xd, ((0, 0), (0, 0), (0, 0), (0, sw - dw)))])
        m = jnp.concatenate([ms[:, :dd], jnp.pad(md, ((0, 0), (0, 0), (0, 0), (0, 0), (0, sw - dw)))])
        x = _blocks(x, w["head"], m, widths=[sw, dw], lengths=[st, dt], tanh_gelu=[True, False], **common)
        s = _blocks(x[:1, :, :st], w["tail"], ms[:, dd:], widths=[sw], lengths=None, tanh_gelu=[True], **common)
        return s[0], x[1, :, :, :dw]

    rows, outputs = {}, {}
    for name, fn, w in (("separate", separate, one), ("paired", paired, {"head": head, "tail": tail})):
        compiled = jax.jit(fn, compiler_options=None if on_cpu else GPU_COMPILER_OPTIONS).lower(w, xs, xd, ms, md).compile()
        timing = time_calls(lambda: compiled(w, xs, xd, ms, md), jax.block_until_ready, warmup=3, iters=args.iters,
                            desc=name)
        outputs[name] = [np.asarray(o, np.float32) for o in compiled(w, xs, xd, ms, md)]
        rows[name] = {"ms": 1e3 * timing["median_s"]}
    for i, (tower, x) in enumerate((("siglip", xs), ("dino", xd))):
        ref = outputs["separate"][i]
        rows["paired"][f"{tower}_max_abs_diff"] = float(np.max(np.abs(outputs["paired"][i] - ref)))
        rows["paired"][f"{tower}_max_abs_update"] = float(np.max(np.abs(ref - np.asarray(x[0], np.float32))))
    for name, row in rows.items():
        print(f"paired_vits {name:9s} {row['ms']:8.3f} ms  {row}")
    return {"images": b, "siglip": [sw, heads, sm, st, sd], "dino": [dw, heads, dm, dt, dd],
            "implementation": implementation, "variants": rows}


LEVERS = {"attention": bench_attention, "arguments": lambda args, on_cpu: bench_arguments(args),
          "stacked": bench_stacked, "paired_vits": bench_paired_vits}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokens", type=int, default=695, help="the LLM sequence at 2 images and a 32-token prompt")
    parser.add_argument("--action-tokens", type=int, default=160)
    parser.add_argument("--depth", type=int, default=32)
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
