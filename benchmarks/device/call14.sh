#!/bin/bash
# Device call 14 (seventh session): a profile of the 2-image predict (SigLIP inline again) with its
# optimised HLO, summarised per model stage against each stage's FLOP floor.
# Prepare: rm -rf .perf13 && mkdir -p .perf13 && cp -r vla_jax benchmarks configs experiments .perf13/
# run(command="cd .perf13 && bash benchmarks/device/call14.sh", carry=[".perf13"]).
source benchmarks/device/steps.sh
rm -rf /tmp/prof /tmp/dump  # a warm machine keeps an earlier call's files
step infer 200 env XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_module_re=jit_predict --xla_dump_hlo_as_text" \
  python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50 --images 2 --profile /tmp/prof --out $R/infer.json
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
h=$(ls /tmp/dump/*jit_predict*after_optimizations.txt 2>/dev/null | sort | head -1)
[ -n "$h" ] && gzip -c "$h" > $R/predict_after_optimizations.txt.gz
python3 benchmarks/trace_summary.py $R/infer_trace.json.gz --hlo $R/predict_after_optimizations.txt.gz \
  --infer-json $R/infer.json --top 14 > $R/trace_summary.txt 2>&1; tail -10 $R/trace_summary.txt
pack
