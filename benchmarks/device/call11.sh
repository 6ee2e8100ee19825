#!/bin/bash
# Device call 11 (prepared in the sixth session, not yet run): what call 10 left unmeasured.
# 1 and 4 images with this tree against the fifth session's code (`base/`, 6084cb7), each in its
# own process; then the 2-image training step with the lighter remat policy against the measured
# `nothing_saveable` (both at batch 6, capped at 74.8 GiB).
# Prepare: rm -rf .perf && mkdir -p .perf/base && cp -r vla_jax benchmarks configs experiments .perf/ &&
#          git archive 6084cb7 vla_jax benchmarks configs experiments | tar -x -C .perf/base
# run(command="cd .perf && bash benchmarks/device/call11.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step infer_14 150 $infer --images 1 4 --out $R/infer_14.json
step infer_14_base 150 bash -c "cd base && PYTHONPATH=\$PWD $infer --images 1 4 --out $R/infer_14_base.json"
train="python3 -m benchmarks.bench_train --size paper --images 2 --scan-layers --attention cudnn --vit-attention xla --iters 5 --warmup 2"
step train_dots 240 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION $train --remat-policy dots_with_no_batch_dims_saveable --out $R/train_dots.json
step train_nothing 200 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION $train --remat-policy nothing_saveable --out $R/train_nothing.json
