#!/bin/bash
# Device call 18 (twelfth session). Serving now pairs the two ViTs (`vla_jax.models.paired_vits`:
# DINOv2 zero-padded to SigLIP's width and tokens, each of their 23 shared blocks one batched
# product): the committed tree (.perf) with a profile at 2 images, the tree before it (.perf_alt,
# f5bdfc0: the ViTs one after the other) in the same call, the PyTorch peer's 2-image forward, 1 and
# 4 images. (A first version that also held the training step and the pairing's micro-measurement
# ran 505 s of device time and was taken back before it returned; this one fits what was left.)
# Prepare: rm -rf .perf .perf_alt && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ && rm -rf .perf/benchmarks/results \
#   && git archive f5bdfc0 vla_jax benchmarks configs experiments | tar -x -C .perf_alt && rm -rf .perf_alt/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call18.sh", carry=[".perf", ".perf_alt"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
rm -rf /tmp/prof /tmp/dump  # a warm machine keeps an earlier call's files
step infer 200 env XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_module_re=jit_predict --xla_dump_hlo_as_text" \
  $infer --images 2 --profile /tmp/prof --out $R/infer.json
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
for m in condition encode decode; do
  h=$(ls /tmp/dump/*jit_predict_${m}.*after_optimizations.txt 2>/dev/null | sort | head -1)
  [ -n "$h" ] && gzip -c "$h" > $R/predict_${m}_after_optimizations.txt.gz
done
pack
step alt 120 bash -c "cd ../.perf_alt && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_alt.json"
step peer 100 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images --out $R/peer.json
step infer14 130 $infer --images 1 4 --out $R/infer14.json
