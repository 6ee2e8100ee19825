#!/bin/bash
# Device call 29 (prepared in the twenty-second session, after call 28 measured every candidate
# prepared before it; none was adopted). Run from the repository root, the committed tree:
# run(command="bash benchmarks/device/call29.sh"), no carry. In order of need (a call cut short by
# its time limit returns what its finished steps measured; each step's results are packed as it ends):
# 1. the committed serving path at 2, 1 and 4 images, and at 2 images a variant with cuBLASLt off
#    (`xla_gpu_enable_cublaslt=false`: in call 28's trace each LLM layer's q/k/v and gate/up
#    products, both cuBLASLt calls that follow a Triton normalisation fusion, wait behind a memset
#    and ~4.4 us of idle, ~0.27 ms a 2-image call; the legacy cuBLAS path may not need the memset);
# 2. the PyTorch peer's forward at 1, 2 and 4 images in the same call (the inference ratio on
#    today's tree; call 25's H100 pair is the figure of record);
# 3. 4 images at batch 6 on today's tree (call 21 measured the thirteenth session's: 732 ms,
#    44.1 GiB); its compilation took 213 s at 2 images in call 28, hence the limit.
source benchmarks/device/steps.sh
step own 170 python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50 --images 2 1 4 \
  --variant no_cublaslt=xla_gpu_enable_cublaslt:false --variant-images 2 --out $R/own.json
step peer 100 python3 -m benchmarks.bench_peer_torch --size paper --images 1 2 4 --train-images --out $R/peer.json
step train4 320 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable --images 4 --iters 3 --warmup 1 \
  --out $R/train4.json
