"""Where a profiled program's GPU time goes: per call, busy vs idle, and the costliest kernels.

    python benchmarks/trace_summary.py TRACE.json.gz   (the perfetto trace under bench_infer --profile DIR)

Reads the perfetto trace that `bench_infer.py --profile DIR` writes (`jax.profiler`, three calls of
the compiled program on device-resident inputs). Kernels on the GPU are split into calls wherever
the GPU sits idle longer than `--call-gap-us` or the first program starts again; for each call it
prints the span from the first kernel's start to the last one's end, the kernels' summed time, and
the idle rest. Then the kernels are grouped by name (times per call, averaged over the calls), by
family (the name without XLA's numeric suffix, so the per-layer copies of one fusion, e.g.
`loop_convert_fusion_12` and `_57`, add up) and by kind: cuBLAS matrix products (`nvjet`/`gemm`),
cuDNN attention (`sdpa`/`fmha`), XLA fusions, and the rest. Then the idle time inside the calls
is charged to the kernel family it waits before: a memset and the idle on either side of it count
for the kernel after the memset (the memsets a library call needs are that call's waits).

With `--hlo` (the programs' optimised HLO texts, as `--xla_dump_to ... --xla_dump_hlo_as_text`
writes them, one file per program; a kernel is looked up in the module its trace event names)
each kernel is also attributed to the model stage its HLO instruction's `op_name` names
(`.../VLA/dino/...` or `.../VLA.encode/dino/...` -> `dino`); library kernels (cuBLAS, cuDNN, memsets), which carry no HLO
name in a trace, take the stage of the kernel before them. Each stage gets its kernels' time and
its span (kernels plus the idle time before each). With `--infer-json` (bench_infer's output, which
records each image count's matrix-product FLOPs per stage and the card's matmul rate) each stage's
time is also set against its own FLOP floor.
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
    """A call ends where the GPU idles longer than `gap_us`, or where the first kernel's program
    (the trace's `hlo_module`) starts again after another one's kernels: a call of several programs
    dispatched back to back (serving's encode and decode) can follow the previous call closely."""
    def module(kernel):
        return kernel.get("args", {}).get("hlo_module")
    first = module(kernels[0])
    calls = [[kernels[0]]]
    for previous, current in zip(kernels, kernels[1:]):
        idle = current["ts"] - (previous["ts"] + previous["dur"]) > gap_us
        restarts = first is not None and module(current) == first != module(previous)
        if idle or restarts:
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


# An instruction line of the HLO text: its name, and the op_name / deduplicated_name of its metadata.
_HLO_LINE = re.compile(r'^\s*(?:ROOT )?%([\w.\-]+) = .*?op_name="([^"]*)"(?:.*?deduplicated_name="([^"]*)")?')


def idle_before(call: list[dict]) -> tuple[collections.Counter, collections.Counter]:
    """The idle microseconds before each kernel family in one call, and how many such waits: a
    memset (`Memset ...`), its own time and the idle on either side go to the family of the kernel
    that follows it."""
    idle, waits = collections.Counter(), collections.Counter()
    pending = 0.0  # memset time and idle carried forward to the next non-memset kernel
    for previous, current in zip(call, call[1:]):
        pending += max(0.0, current["ts"] - (previous["ts"] + previous["dur"]))
        if current["name"].lower().startswith("memset"):
            pending += current["dur"]
            continue
        if pending > 0:
            idle[family(current["name"])] += pending
            waits[family(current["name"])] += 1
        pending = 0.0
    return idle, waits


def stage_of(op_name: str) -> str:
    """'jit(predict)/VLA/dino/blocks_0/qkv/dot_general' or 'jit(predict_encode)/VLA.encode/dino/...'
    -> 'dino'; 'llm.embed' counts as 'llm'; the VLA's own ops between its modules (the sequence's
    assembly, the prompt condition) -> 'VLA glue'; every ViT's fused FiLM run on its own
    (`FusedFiLM`, serving's condition program) -> 'film'; both ViTs in serving's paired layout
    (`paired_vits`) -> 'vits'; other ops outside the model (input casts, the codec's decode) ->
    'outside the VLA'."""
    if "/FusedFiLM/" in op_name:
        return "film"
    if "/paired_vits/" in op_name:
        return "vits"
    if not re.search(r"/VLA(\.\w+)?/", op_name):
        return "outside the VLA"
    match = re.search(r"/VLA(?:\.\w+)?/([^/]+)/", op_name)
    return match.group(1).split(".")[0] if match else "VLA glue"


def kernel_stages(hlo_text: str) -> dict[tuple[str | None, str], str | None]:
    """(module, kernel name) -> the stage of the HLO instructions that launch it (None where they
    span several stages). The module is the text's `HloModule` name (None without that header), as
    a trace's kernels carry it in `args.hlo_module`. A kernel is named after its instruction, or
    after the `deduplicated_name` that instructions sharing one kernel carry, with '.' written '_'."""
    header = re.search(r"^HloModule ([\w.\-]+)", hlo_text, re.MULTILINE)
    module = header.group(1) if header else None
    stages: dict[tuple[str | None, str], str | None] = {}
    for line in hlo_text.splitlines():
        match = _HLO_LINE.match(line)
        if match is None:
            continue
        name, op_name, shared = match.groups()
        kernel = (module, (shared or name).replace(".", "_"))
        stage = stage_of(op_name)
        stages[kernel] = stage if stages.get(kernel, stage) == stage else None
    return stages


def stage_times(call: list[dict], stages: dict[tuple[str | None, str], str | None]) -> dict[str, dict[str, float]]:
    """Per stage (in order of first appearance): summed kernel time and span (kernels plus the idle
    time before each), in us. Kernels with no single stage take the previous kernel's."""
    out: dict[str, dict[str, float]] = {}
    current = "unattributed"
    for previous, event in zip([None] + call[:-1], call):
        module = event.get("args", {}).get("hlo_module")
        current = stages.get((module, event["name"])) or stages.get((None, event["name"])) or current
        row = out.setdefault(current, {"busy_us": 0.0, "span_us": 0.0, "kernels": 0})
        idle = 0.0 if previous is None else max(0.0, event["ts"] - previous["ts"] - previous["dur"])
        row["busy_us"] += event["dur"]
        row["span_us"] += event["dur"] + idle
        row["kernels"] += 1
    return out


def stage_floors_us(infer_json: str) -> tuple[dict[str, float], str]:
    """Each stage's FLOP floor in us for the profiled image count of a bench_infer output, and a
    line naming it."""
    with open(infer_json) as handle:
        record = json.load(handle)
    rows = [r for r in record["results"] if "variant" not in r and "flops_by_stage" in r]
    row = next((r for r in rows if r["images"] == record.get("profile_images")), None)
    if row is None:
        raise ValueError(f"trace_summary: {infer_json} has no 'flops_by_stage' row for the profiled "
                         f"image count {record.get('profile_images')!r} (written by bench_infer --profile?)")
    rate = record["matmul_tflops"] * 1e12
    floors = {stage: 1e6 * f / rate for stage, f in row["flops_by_stage"].items()}
    floors["vits"] = floors.get("siglip", 0.0) + floors.get("dino", 0.0)  # the paired layout's one stage
    return (floors,
            f"{row['images']} images, floors at {record['matmul_tflops']:.0f} TFLOP/s")


def print_stages(full: list[list[dict]], stages: dict[tuple[str | None, str], str | None], infer_json: str | None) -> None:
    floors, label = stage_floors_us(infer_json) if infer_json else ({}, "")
    print(f"by model stage{f' ({label})' if label else ''}:")
    per_call = [stage_times(call, stages) for call in full]
    for stage, first in per_call[0].items():
        busy = sum(c[stage]["busy_us"] for c in per_call) / len(per_call)
        span = sum(c[stage]["span_us"] for c in per_call) / len(per_call)
        line = f"  {stage:<20} {first['kernels']:5d} kernels  busy {busy / 1e3:6.2f} ms  span {span / 1e3:6.2f} ms"
        if floors.get(stage):
            line += f"  floor {floors[stage] / 1e3:6.2f} ms  span/floor {span / floors[stage]:5.2f}"
        print(line)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trace", help="a *.trace.json.gz from jax.profiler")
    parser.add_argument("--call-gap-us", type=float, default=1500.0)
    parser.add_argument("--top", type=int, default=12)
    parser.add_argument("--hlo", nargs="+", default=None,
                        help="the programs' optimised HLO texts (one file each): times per model stage")
    parser.add_argument("--infer-json", default=None, help="bench_infer's output: each stage's FLOP floor")
    args = parser.parse_args(argv)
    if args.infer_json and not args.hlo:
        parser.error("--infer-json sets each model stage against its floor: it needs --hlo to find the stages")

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
    idle, waits = collections.Counter(), collections.Counter()
    for call in full:
        call_idle, call_waits = idle_before(call)
        for name in call_idle:
            idle[name] += call_idle[name] / len(full)
            waits[name] += call_waits[name] / len(full)
    print("idle (and memsets) before each kernel family:")
    for name, us in idle.most_common(args.top):
        print(f"  {name[:64]:<64} {us / 1e3:7.3f} ms  x{waits[name]:.0f}  ({us / waits[name]:.2f} us each)")
    if args.hlo:
        stages = {}
        for path in args.hlo:
            opener = gzip.open if path.endswith(".gz") else open
            with opener(path, "rt") as handle:
                found = kernel_stages(handle.read())
            if not found:
                raise ValueError(f"trace_summary: {path} has no HLO instruction with an op_name "
                                 "(expected the *after_optimizations.txt that --xla_dump_hlo_as_text writes)")
            stages |= found
        print_stages(full, stages, args.infer_json)


if __name__ == "__main__":
    main()
