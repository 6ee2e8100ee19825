"""Time the `paper` model's inference forward pass (bf16 base, hand head off) on an accelerator.

    python benchmarks/paper_forward.py [--images 2] [--prompt 24] [--scan]

Builds the 7B model from random parameters (no download), casts the frozen base to bf16 and
reports compile time and the median forward latency at batch 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from vla_jax.models import sizes, vla
from vla_jax.models.lora import merge_lora
from vla_jax.models.trainable import cast_params


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--images", type=int, default=2)
    parser.add_argument("--prompt", type=int, default=24)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--scan", action="store_true", help="lax.scan over stacked LLM layers")
    args = parser.parse_args()
    config = sizes.get_config("paper")
    if args.scan:
        config = dataclasses.replace(config, llm=dataclasses.replace(config.llm, scan_layers=True))
    params = cast_params(vla.init(jax.random.key(0), config))  # cast first: f32 7B twice would not fit
    params = merge_lora(params, config.lora)
    batch = vla.example_batch(config, 1, args.images, args.prompt)
    forward = jax.jit(lambda p, b: vla.apply(p, b, config, train=False, hand_head=False)[0]["actions"])
    start = time.perf_counter()
    jax.block_until_ready(forward(params, batch))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(args.steps):
        start = time.perf_counter()
        jax.block_until_ready(forward(params, batch))
        times.append(time.perf_counter() - start)
    print(json.dumps({"images": args.images, "prompt": args.prompt, "scan": args.scan,
                      "sequence_length": config.sequence_length(args.images, args.prompt),
                      "compile_s": round(compile_s, 1), "forward_ms_median": round(1e3 * float(np.median(times)), 2),
                      "device": str(jax.devices()[0]), "jax": jax.__version__}))


if __name__ == "__main__":
    main()
