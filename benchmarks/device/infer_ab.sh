#!/bin/bash
# Inference A/B on the paper size, run from a tree's copy (.perf) beside another (../.perf_alt):
# this tree at 2 images with a profile and its optimised HLO, the other tree at 2 images in the
# same call, the PyTorch peer's 2-image forward, then this tree at 1 and 4 images.
# Sourced by the device calls that ran it (call18.sh, call22.sh; their headers say which trees).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
profiled_infer 200 $infer --images 2
step alt 120 bash -c "cd ../.perf_alt && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_alt.json"
step peer 100 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images --out $R/peer.json
step infer14 130 $infer --images 1 4 --out $R/infer14.json
