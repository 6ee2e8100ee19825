#!/bin/bash
# Device call 29 (twentieth session): the training figures of issue 9 again on the tree that serves
# today (calls 19-21 measured the thirteenth session's): LoRA r=32 at batch 6 with 2 images, the
# `paper` size's remat policy, ours and the PyTorch peer in the same call (as call 19), then
# 4 images at batch 6 (as call 21). (Prepared as call 28's second half in the nineteenth session,
# whose machine was taken back before it returned.)
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call29.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable"
step train 200 $train --images 2 --iters 5 --warmup 2 --out $R/train.json
step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images --train-images 2 --out $R/peer_train.json
step train4 200 $train --images 4 --iters 3 --warmup 1 --out $R/train4.json
