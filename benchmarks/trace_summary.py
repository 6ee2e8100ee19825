"""Where a profiled program's GPU time goes: per call, busy vs idle, and the costliest kernels.

    python benchmarks/trace_summary.py benchmarks/results/2026-12-12_h100/infer_trace.json.gz

Reads the perfetto trace that `bench_infer.py --profile DIR` writes (`jax.profiler`, three calls of
the compiled program on device-resident inputs). Kernels on the GPU are split into calls wherever
the GPU sits idle longer than `--call-gap-us`; for each call it prints the span from the first
kernel's start to the last one's end, the kernels' summed time, and the idle rest. Then the kernels
are grouped by name (times per call, averaged over the calls), by family (the name without XLA's
numeric suffix, so the per-layer copies of one fusion, e.g. `loop_convert_fusion_12` and `_57`,
add up) and by kind: cuBLAS matrix products (`nvjet`/`gemm`), cuDNN attention (`sdpa`/`fmha`),
XLA fusions, and the rest.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re


def gpu_kernels(trace: dict) -> list[dict]:
    """Complete events ("X") of the trace's GPU process, in start order."""
    gpu_pids = {e["pid"] for e in trace["traceEvents"]
                if e.get("ph") == "M" and e.get("name") == "process_name" and "GPU" in e["args"]["name"]}
    if not gpu_pids:
        raise ValueError("trace_summary: the trace has no '/device:GPU' process (was it recorded on a GPU?)")
    return sorted((e for e in trace["traceEvents"] if e.get("ph") == "X" and e["pid"] in gpu_pids),
                  key=lambda e: e["ts"])


def split_calls(kernels: list[dict], gap_us: float) -> list[list[dict]]:
    calls = [[kernels[0]]]
    for previous, current in zip(kernels, kernels[1:]):
        if current["ts"] - (previous["ts"] + previous["dur"]) > gap_us:
            calls.append([])
        calls[-1].append(current)
    return calls


def kind(name: str) -> str:
    lowered = name.lower()
    if "nvjet" in lowered or "gemm" in lowered or "cutlass" in lowered:
        return "matrix products"
    if "sdpa" in lowered or "fmha" in lowered or "flash" in lowered:
        return "attention"
    if "fusion" in lowered or "concatenate" in lowered:
        return "XLA fusions and copies"
    return "other"


def family(name: str) -> str:
    """XLA's kernel name without its numeric suffix: `loop_add_fusion_29` -> `loop_add_fusion`."""
    return re.sub(r"_\d+$", "", name)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trace", help="a *.trace.json.gz from jax.profiler")
    parser.add_argument("--call-gap-us", type=float, default=1500.0)
    parser.add_argument("--top", type=int, default=12)
    args = parser.parse_args(argv)

    with gzip.open(args.trace) as handle:
        kernels = gpu_kernels(json.load(handle))
    calls = split_calls(kernels, args.call_gap_us)
    for i, call in enumerate(calls):
        span = call[-1]["ts"] + call[-1]["dur"] - call[0]["ts"]
        busy = sum(e["dur"] for e in call)
        print(f"call {i}: {len(call)} kernels  span {span / 1e3:.2f} ms  busy {busy / 1e3:.2f} ms  "
              f"idle {(span - busy) / 1e3:.2f} ms")
    full = [c for c in calls if len(c) == max(len(c) for c in calls)]
    by_name, by_family, by_kind = collections.Counter(), collections.Counter(), collections.Counter()
    count, family_count = collections.Counter(), collections.Counter()
    for call in full:
        for e in call:
            by_name[e["name"]] += e["dur"] / len(full)
            by_family[family(e["name"])] += e["dur"] / len(full)
            by_kind[kind(e["name"])] += e["dur"] / len(full)
            count[e["name"]] += 1 / len(full)
            family_count[family(e["name"])] += 1 / len(full)
    print(f"per call, averaged over the {len(full)} complete calls:")
    for name, us in by_kind.most_common():
        print(f"  {name:<24} {us / 1e3:7.2f} ms")
    for name, us in by_name.most_common(args.top):
        print(f"  {name[:64]:<64} {us / 1e3:7.3f} ms  x{count[name]:.0f}")
    print("by family:")
    for name, us in by_family.most_common(args.top):
        print(f"  {name[:64]:<64} {us / 1e3:7.3f} ms  x{family_count[name]:.0f}")


if __name__ == "__main__":
    main()
