#!/bin/bash
# Device call 9 (sixth session): the largest 2-image training batch, still unmeasured (call6.sh's
# `fit` step alone: batch-6 plan, then a batch-12 probe, then the largest batch predicted to fit).
# run(command="cd .perf && bash benchmarks/device/call9.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
step fit 420 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --compile-cache /tmp/jaxcache --size paper --images 2 --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable --iters 2 --warmup 1 --fit 2 --fit-probe 12 --out $R/fit.json
pack
