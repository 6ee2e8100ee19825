#!/bin/bash
# Device call 2, the inference levers: ours at 2 images against the previous commit's inference
# path (../.perf_base, a copy of the same folders at the commit before the change under test), so
# one call gives the change's effect, and the scanned LLM with XLA's dynamic-slice fusion.
# run(command="cd .perf && bash benchmarks/device/call2.sh", carry=[".perf", ".perf_base"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --compile-cache /tmp/jaxcache --size paper --attention cudnn --warmup 3 --iters 20 --images 2"
step infer 80 $infer --out $R/infer.json
[ -d ../.perf_base ] && (cd ../.perf_base && export PYTHONPATH=$PWD && step infer_base 80 $infer --out $R/infer_base.json)
step infer_scan 80 env XLA_FLAGS=--xla_gpu_enable_dynamic_slice_fusion=true $infer --scan-layers --out $R/infer_scan.json
pack
