#!/bin/bash
# Device call 17 (eleventh session). Call 16 (H100) timed the ninth session's two mask-free attention
# calls at 20.70 ms for 2 images against 20.28 ms for the same three serving programs with the one
# masked call (1c5c56f): the per-layer attention fell from ~47 to ~37 us, but the copies it needs
# (the causal part's key/value slices, the rolled keys/values, the joined outputs) cost more, and it
# was reverted. This call measures the reverted tree (.perf) for the final figures in the same call
# as the PyTorch peer (2 images, the peer, 1 and 4 images), then the two-call tree again (.perf_alt,
# the order reversed from call 16). Two fuller versions (a profile, our training step) were taken
# back before they returned; this is the one that fitted the device time left.
# Prepare: rm -rf .perf .perf_alt && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && git archive f79e74a vla_jax benchmarks configs experiments | tar -x -C .perf_alt
# run(command="cd .perf && bash benchmarks/device/call17.sh", carry=[".perf", ".perf_alt"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step infer 120 $infer --images 2 --out $R/infer.json
step peer 100 python3 -m benchmarks.bench_peer_torch --size paper --images 1 2 4 --train-images 2 --out $R/peer.json
step infer14 130 $infer --images 1 4 --out $R/infer14.json
step alt 100 bash -c "cd ../.perf_alt && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_alt.json"
