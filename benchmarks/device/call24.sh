#!/bin/bash
# Device call 24 (fourteenth session): the committed serving path at 2 images with the unprofiled
# host split (`bench_infer`'s "host_split": each program's dispatch, the call until it returns, the
# wait for the chunk; host and device-resident inputs).
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call24.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
step infer 200 python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50 --images 2 \
  --out $R/infer.json
