#!/bin/bash
# Device call 22 (fourteenth session; both changes measured no faster and were reverted after it).
# The tree measured (0ae415f) folds each LLM layer's two RMSNorm weights into
# the kernels they feed (`llama.fold_norms`, `LlamaConfig.folded_norms`) and gives each paired ViT
# tower its own GELU on its own slice instead of a select between both: the working tree (.perf)
# with a profile at 2 images, the tree before it (.perf_alt, 021d914) in the same call, the PyTorch
# peer's 2-image forward, then 1 and 4 images (call23.sh: XLA option variants).
# Prepare: rm -rf .perf .perf_alt && mkdir -p .perf .perf_alt \
#   && git archive 0ae415f vla_jax benchmarks configs experiments | tar -x -C .perf && rm -rf .perf/benchmarks/results \
#   && git archive 021d914 vla_jax benchmarks configs experiments | tar -x -C .perf_alt && rm -rf .perf_alt/benchmarks/results \
#   && cp benchmarks/device/call22.sh benchmarks/device/call23.sh .perf/benchmarks/device/
# run(command="cd .perf && bash benchmarks/device/call22.sh", carry=[".perf", ".perf_alt"]).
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
