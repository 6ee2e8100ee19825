#!/bin/bash
# Device call 18 (prepared in the eleventh session, not yet run). The committed training step (the
# LLM's attention as one masked cuDNN call again, after the revert) in the same call as the PyTorch
# peer: batch 6 with 2 images; then the peer; then the lever still unmeasured on a device, a lighter
# remat policy (`dots_with_no_batch_dims_saveable`: the 2-image step uses ~35 of 75 GiB at batch 6,
# so products could be saved instead of recomputed); then 4 images at batch 6 with the committed
# policy. In that order of priority.
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call18.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --iters 5 --warmup 2"
step train 200 $train --images 2 --remat-policy nothing_saveable --out $R/train.json
step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images 2 4 --out $R/peer.json
step remat 200 $train --images 2 --remat-policy dots_with_no_batch_dims_saveable --out $R/train_dots.json
step train4 200 $train --images 4 --remat-policy nothing_saveable --out $R/train4.json
