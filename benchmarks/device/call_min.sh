#!/bin/bash
# The smallest useful device call (for a nearly spent device budget): our 2-image inference against
# the floor, then the PyTorch peer's 2-image inference and batch-6 training, on the same card.
set -u
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD TF_CPP_MIN_LOG_LEVEL=2
R=$OUT/r; mkdir -p $R
pack() { tar czf $OUT/results.tar.gz -C $OUT r; }
step() { local name=$1 limit=$2; shift 2; echo "=== $name $(date +%T)"; local t0=$SECONDS
  timeout $limit "$@" > $R/$name.log 2>&1; echo "rc=$? ${name} $((SECONDS-t0))s" | tee -a $R/summary.txt; grep -E "^(peer|infer|train|bf16)" $R/$name.log; tail -2 $R/$name.log; pack; }
nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm,power.limit,driver_version --format=csv,noheader | tee $R/gpu.txt
step infer_cudnn 95 python3 -m benchmarks.bench_infer --compile-cache /tmp/jaxcache --size paper --images 2 --attention cudnn --iters 20 --warmup 3 --out $R/infer_cudnn.json
step peer 70 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images 2 --iters 15 --train-iters 4 --warmup 2 --out $R/peer.json
