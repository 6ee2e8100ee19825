#!/bin/bash
# Device call 18 (twelfth session). First the lever call 16's profile pointed at: the two ViTs' blocks
# paired into batched products (`bench_levers --levers paired_vits`: DINOv2 zero-padded to SigLIP's
# width and tokens) against the two run one after the other, 2 and 4 images; then the committed
# training step (batch 6, 2 images) in the same call as the PyTorch peer; then the lighter remat
# policy and 4 images at batch 6. In that order of priority.
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call18.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
levers="python3 -m benchmarks.bench_levers --levers paired_vits --iters 50"
step paired2 120 $levers --images 2 --out $R/paired2.json
step paired4 120 $levers --images 4 --out $R/paired4.json
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --iters 5 --warmup 2"
step train 200 $train --images 2 --remat-policy nothing_saveable --out $R/train.json
step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images 2 4 --out $R/peer.json
step remat 200 $train --images 2 --remat-policy dots_with_no_batch_dims_saveable --out $R/train_dots.json
