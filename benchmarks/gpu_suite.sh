#!/bin/bash
# The GPU benchmarks behind docs/PERFORMANCE.md's figures of record, on whatever card is present:
#     bash benchmarks/gpu_suite.sh OUT_DIR
# Writes OUT_DIR/{gpu.txt,infer.json,peer.json,train2.json,train4.json} and a log per step; a step
# that fails or outruns its limit is logged and the rest still run. Both frameworks get the memory
# of an 80 GB H100 (JAX's 0.94 of 79.6 GiB), also on a larger card, so figures compare across cards.
set -u
OUT=${1:?usage: bash benchmarks/gpu_suite.sh OUT_DIR}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD TF_CPP_MIN_LOG_LEVEL=2
CAP_GIB=74.8
MEM_FRACTION=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1 \
  | awk -v cap=$CAP_GIB '{f = cap * 1024 / $1; print (f > 0.94 ? 0.94 : f)}')
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,power.limit,driver_version --format=csv > "$OUT/gpu.txt"
git rev-parse HEAD >> "$OUT/gpu.txt" 2>/dev/null

# `step NAME LIMIT_S CMD...`: CMD under a time limit, its output in OUT/NAME.log.
step() { local name=$1 limit=$2; shift 2; local t0=$SECONDS
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "rc=$? $name $((SECONDS - t0)) s" | tee -a "$OUT/summary.txt"; }

step infer 300 python3 -m benchmarks.bench_infer --size paper --images 1 2 4 --attention cudnn \
  --warmup 5 --iters 50 --out "$OUT/infer.json"
step peer 300 python3 -m benchmarks.bench_peer_torch --size paper --out "$OUT/peer.json"
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable"
step train2 300 $train --images 2 --iters 5 --warmup 2 --out "$OUT/train2.json"
step train4 300 $train --images 4 --iters 3 --warmup 1 --out "$OUT/train4.json"
