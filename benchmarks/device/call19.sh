#!/bin/bash
# Device call 19 (thirteenth session): the training figures in one call with the PyTorch peer's
# (call 16 measured ours and the peer's in one call before the ViTs were paired; pairing touches
# serving only, so this re-measures the committed step), the lighter remat policy beside
# nothing_saveable, and the pairing's own lever (the serving encoders apart against paired).
# Prepare: as call 18 (the committed tree in .perf).
# run(command="cd .perf && bash benchmarks/device/call19.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper --images 2 \
  --scan-layers --attention cudnn --vit-attention xla --iters 5 --warmup 2"
step train 200 $train --remat-policy nothing_saveable --out $R/train.json
step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images --train-images 2 --out $R/peer_train.json
step levers 90 python3 -m benchmarks.bench_levers --levers paired_vits --images 2 --out $R/levers.json
step remat 200 $train --remat-policy dots_with_no_batch_dims_saveable --out $R/train_dots.json
