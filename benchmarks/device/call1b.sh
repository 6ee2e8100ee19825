#!/bin/bash
# Device call 1b: training at batch 6 with 2 and 4 images.
set -u
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD TF_CPP_MIN_LOG_LEVEL=2 XLA_PYTHON_CLIENT_MEM_FRACTION=0.94
R=$OUT/r; mkdir -p $R
pack() { tar czf $OUT/results.tar.gz -C $OUT r; }
step() { local name=$1 limit=$2; shift 2; echo "=== $name $(date +%T)"; local t0=$SECONDS
  timeout $limit "$@" > $R/$name.log 2>&1; echo "rc=$? ${name} $((SECONDS-t0))s" | tee -a $R/summary.txt; grep -E "^(peer|infer|train|bf16|largest)" $R/$name.log; pack; }
step train_scan_noremat 260 python3 -m benchmarks.bench_train --size paper --images 2 4 --scan-layers --attention cudnn --out $R/train_scan_noremat.json
step train_scan_dots 260 python3 -m benchmarks.bench_train --size paper --images 2 4 --scan-layers --attention cudnn --remat-policy dots_with_no_batch_dims_saveable --out $R/train_scan_dots.json
pack
