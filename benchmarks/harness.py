"""What every benchmark shares: timing (median after warm-up), the environment record, JSON output.

Framework-neutral: `time_calls` takes the function to time and a `sync` that waits for its result
(`jax.block_until_ready`, or `torch.cuda.synchronize`), so a device's asynchronous queue never
leaks out of the timed region. JAX-specific helpers (random parameters, the card's measured bf16
matmul rate, peak device memory) import JAX only when called, so the PyTorch peer can run in a
process that never initialises JAX's GPU allocator.
"""

from __future__ import annotations

import datetime
import functools
import json
import os
import platform
import socket
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

from tqdm import tqdm


def time_calls(fn: Callable[[], Any], sync: Callable[[Any], Any], *, warmup: int, iters: int,
               desc: str = "timing") -> dict:
    """Seconds per call of `fn()`: median, 10th/90th percentiles and every sample.

    Each call is synchronised before the clock is read, so a sample is one call's latency (the
    quantity a robot waits for), not a pipelined throughput.
    """
    for _ in range(warmup):
        sync(fn())
    samples = []
    for _ in tqdm(range(iters), desc=desc, leave=False, disable=iters < 5):
        start = time.perf_counter()
        sync(fn())
        samples.append(time.perf_counter() - start)
    ordered = sorted(samples)
    return {"median_s": statistics.median(samples), "p10_s": ordered[len(ordered) // 10],
            "p90_s": ordered[(9 * len(ordered)) // 10], "iters": iters, "warmup": warmup, "samples_s": samples}


def environment(extra: dict | None = None) -> dict:
    """Date, host, Python, command line and the versions of whatever ML stack is imported."""
    versions = {}
    for name in ("jax", "jaxlib", "flax", "optax", "torch", "transformers", "timm", "peft", "mujoco", "numpy"):
        module = sys.modules.get(name)
        if module is not None:
            versions[name] = getattr(module, "__version__", "?")
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "host": socket.gethostname(), "python": platform.python_version(),
            "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]), "versions": versions,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), **(extra or {})}


def write_json(path: str | os.PathLike | None, record: dict) -> None:
    """Write `record` as indented JSON (and print a one-line pointer); `None` prints it instead."""
    text = json.dumps(record, indent=2, default=float)
    if path is None:
        print(text)
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text + "\n")
    print(f"wrote {path}")


def enable_compilation_cache(directory: str) -> None:
    """JAX's persistent compilation cache, so a program compiled twice (AOT and through jit, or in two
    benchmark processes on one machine) compiles once."""
    import jax

    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def jax_device_info() -> dict:
    import jax

    device = jax.devices()[0]
    return {"platform": device.platform, "device_kind": device.device_kind, "device_count": jax.device_count()}


def jax_peak_memory_bytes() -> int | None:
    """Peak bytes the JAX allocator has held on device 0 since start-up (None where not reported)."""
    import jax

    stats = jax.devices()[0].memory_stats()
    return None if stats is None else stats.get("peak_bytes_in_use")


def random_params(abstract: Any, seed: int, dtype: Any = None, scale: float = 0.02) -> Any:
    """A parameter tree of the given shapes filled with N(0, scale^2) values (never zeros, which
    can run faster than real data), in `dtype` (None: each leaf's own), made on the device.

    One small program per distinct (shape, dtype), called once per leaf with its own key: a 7B tree
    has ~2,000 leaves but ~50 distinct shapes, and one program making every leaf at once took XLA
    over five minutes to compile (each leaf's RNG became its own fusion)."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree.flatten(abstract)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    filled = [_normal_program(tuple(leaf.shape), jnp.dtype(dtype or leaf.dtype).name, scale)(key)
              for key, leaf in zip(tqdm(keys, desc="random params", leave=False, disable=len(leaves) < 100), leaves)]
    return jax.tree.unflatten(treedef, filled)


@functools.cache
def _normal_program(shape: tuple, dtype: str, scale: float):
    import jax
    import jax.numpy as jnp

    return jax.jit(lambda key: (scale * jax.random.normal(key, shape, jnp.float32)).astype(dtype))


def measured_matmul_tflops(size: int = 8192, batch: int = 8, iters: int = 20, float32_output: bool = False) -> float:
    """The card's bf16 matrix-product rate through JAX (float32 accumulation), on random data.

    `batch` products per call, so launch and synchronisation overheads vanish from the rate. The
    products write bfloat16, as the model's do. `float32_output`: float32 products cast to
    bfloat16 afterwards, whose extra writes and cast hold the rate at ~620-640 TFLOP/s on an H100
    where the model's own products run at ~710; kept to compare with figures taken that way.
    """
    import jax
    import jax.numpy as jnp

    if jax.devices()[0].platform == "cpu":
        size, batch, iters = 256, 2, 3
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (batch, size, size), jnp.bfloat16)
    b = jax.random.normal(kb, (size, size), jnp.bfloat16)
    accumulate = jnp.float32 if float32_output else None  # None: bf16 out (float32 accumulation inside)
    product = jax.jit(lambda x, y: jnp.einsum("bij,jk->bik", x, y, preferred_element_type=accumulate).astype(jnp.bfloat16))
    timing = time_calls(lambda: product(a, b), jax.block_until_ready, warmup=3, iters=iters, desc="matmul")
    return 2 * batch * size ** 3 / timing["median_s"] / 1e12
