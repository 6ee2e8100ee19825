#!/bin/bash
# Device call 24 (fifteenth session): the LLM's attention with the VLA mask at the 2-image shape,
# cuDNN's against `pallas_attention`'s kernel at several tilings (`bench_levers --levers
# attention`); then the 2-image serving path with the LLM on the kernel (the working tree, .perf,
# with a profile and its HLO; its unprofiled host split in infer.json), the committed tree before it
# (.perf_alt, c32112b: cuDNN's kernel with the mask as a bias) and the working tree with the
# kernel's other tiling (.perf_t) in the same call, then the PyTorch peer's 2-image forward.
# Prepare: rm -rf .perf .perf_alt .perf_t && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ && rm -rf .perf/benchmarks/results \
#   && git archive c32112b vla_jax benchmarks configs experiments | tar -x -C .perf_alt \
#   && rm -rf .perf_alt/benchmarks/results && cp -r .perf .perf_t \
#   && sed -i 's/    block_q: int = 64/    block_q: int = 128/; s/    num_warps: int = 4/    num_warps: int = 8/' \
#      .perf_t/vla_jax/models/pallas_attention.py
# run(command="cd .perf && bash benchmarks/device/call24.sh", carry=[".perf", ".perf_alt", ".perf_t"]).
source benchmarks/device/steps.sh
step attention 200 python3 -m benchmarks.bench_levers --levers attention --tokens 706 --depth 32 --iters 50 \
  --tilings 64x64w4s2 64x64w4s3 128x64w4s3 128x64w8s2 128x128w8s2 64x128w4s3 32x64w4s3 --out $R/levers.json
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step alt 120 bash -c "cd ../.perf_alt && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_alt.json"
profiled_infer 200 $infer --images 2
step tiling 120 bash -c "cd ../.perf_t && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_tiling.json"
step peer 100 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images --out $R/peer.json
