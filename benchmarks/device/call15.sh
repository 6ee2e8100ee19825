#!/bin/bash
# Device call 15 (eighth session): serving as three programs (`inference.Predict`: the prompt's FiLM
# modulations once per prompt, the encoders, the decoder, dispatched back to back) against the
# single program of 948c0aa, each in its own process of the same call, at 2 images, with a
# profile of the new path with the three programs' optimised HLO, per model stage; the
# PyTorch peer's forward at 1, 2 and 4 images; the new path at 1 and 4 images.
# Prepare: rm -rf .perf .perf_base && mkdir -p .perf .perf_base && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && git archive 948c0aa vla_jax benchmarks configs experiments | tar -x -C .perf_base
# run(command="cd .perf && bash benchmarks/device/call15.sh", carry=[".perf", ".perf_base"]);
# CALL15_PEER=0 stops after the two 2-image steps (the run of this session, short of device time).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
rm -rf /tmp/prof /tmp/dump  # a warm machine keeps an earlier call's files
step infer 240 env XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_module_re=jit_predict --xla_dump_hlo_as_text" \
  $infer --images 2 --profile /tmp/prof --out $R/infer.json
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
hlo=()
for m in condition encode decode; do
  h=$(ls /tmp/dump/*jit_predict_${m}.*after_optimizations.txt 2>/dev/null | sort | head -1)
  [ -n "$h" ] && gzip -c "$h" > $R/predict_${m}_after_optimizations.txt.gz && hlo+=($R/predict_${m}_after_optimizations.txt.gz)
done
[ -n "$f" ] && [ ${#hlo[@]} -gt 0 ] && python3 benchmarks/trace_summary.py $R/infer_trace.json.gz --hlo "${hlo[@]}" \
  --infer-json $R/infer.json --top 14 > $R/trace_summary.txt 2>&1; tail -12 $R/trace_summary.txt
pack
step base 150 bash -c "cd ../.perf_base && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_base.json"
[ "${CALL15_PEER:-1}" = 1 ] && step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images 1 2 4 --train-images --out $R/peer.json
[ "${CALL15_PEER:-1}" = 1 ] && step infer14 120 $infer --images 1 4 --out $R/infer14.json
