#!/bin/bash
# Device calls 20 and 21 (thirteenth session): the 4-image training step at batch 6 under both remat
# policies, after call 19 timed them at 2 images. Each ran as its own call (the device time left
# allowed one step a call), as `source benchmarks/device/steps.sh && step train4 ...` typed inline:
# this file is that line with the policy as its argument (call 20: dots_with_no_batch_dims_saveable,
# out train4_dots.json, --iters 3 --warmup 1, limit 230 s; call 21: nothing_saveable, out train4.json).
# Prepare: as call 18 (the committed tree in .perf). run(command="cd .perf && bash benchmarks/device/call20.sh POLICY", carry=[".perf"]).
source benchmarks/device/steps.sh
policy=$1; out=$R/train4$([ "$policy" = nothing_saveable ] || echo _dots).json
step train4 200 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper --images 4 \
  --scan-layers --attention cudnn --vit-attention xla --iters 3 --warmup 1 --remat-policy $policy --out $out
