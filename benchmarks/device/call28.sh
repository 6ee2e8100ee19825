#!/bin/bash
# Device call 28 (nineteenth session): first the LLM's attention alone (`bench_levers --levers
# attention`, 32 calls chained): cuDNN's and our VLA-mask kernel at 706 tokens, and JAX's
# Mosaic-GPU flash kernel (Hopper: TMA, warpgroup products, warp specialisation) plain causal at
# 768 against cuDNN's causal at 768, to see what a VLA-mask kernel built that way could reach
# (ours: 40.7 us a layer in the model, cuDNN's plain causal 32.6 us at 706, call 24). Then the
# training figures of issue 9 again on the tree that serves today (calls 19-21 measured the
# thirteenth session's): LoRA r=32 at batch 6 with 2 images, the `paper` size's remat policy, ours
# and the PyTorch peer in the same call (as call 19), then 4 images at batch 6 (as call 21).
# Not run in the nineteenth session (its training steps only, then): the machine it started was
# taken back before the call returned, and no other could be started in the device time left.
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call28.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
step attention 120 python3 -m benchmarks.bench_levers --levers attention --out $R/attention.json
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable"
step train 200 $train --images 2 --iters 5 --warmup 2 --out $R/train.json
step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images --train-images 2 --out $R/peer_train.json
step train4 200 $train --images 4 --iters 3 --warmup 1 --out $R/train4.json
