#!/bin/bash
# Device call 16 (ninth session): the LLM's attention as two mask-free cuDNN calls
# (`llama.AttentionLayout`: the causal part as one causal call, the action block over its keys
# rolled to the front with a key length) on top of the three serving programs of the eighth
# session (`inference.Predict`), against both earlier states in the same call, at 2 images:
# 948c0aa (one program, the masked attention) and 1c5c56f (three programs, the masked attention).
# A profile of the new path with its three programs' optimised HLO, per model stage; the PyTorch
# peer's forward at 1, 2 and 4 images and its training step at 2; our training step at batch 6
# with 2 images (the attention's cuDNN backward now runs with key lengths); the new path at 1 and 4.
# In that order of priority: the two 2-image inference steps, the peer, our training step, then the rest.
# Prepare: rm -rf .perf .perf_base .perf_mid && mkdir -p .perf .perf_base .perf_mid \
#   && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && git archive 948c0aa vla_jax benchmarks configs experiments | tar -x -C .perf_base \
#   && git archive 1c5c56f vla_jax benchmarks configs experiments | tar -x -C .perf_mid
# run(command="cd .perf && bash benchmarks/device/call16.sh", carry=[".perf", ".perf_base", ".perf_mid"]).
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
step peer 120 python3 -m benchmarks.bench_peer_torch --size paper --images 1 2 4 --train-images 2 --out $R/peer.json
step train 240 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper --images 2 \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable --iters 5 --warmup 2 --out $R/train.json
step mid 150 bash -c "cd ../.perf_mid && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_mid.json"
step infer14 150 $infer --images 1 4 --out $R/infer14.json
