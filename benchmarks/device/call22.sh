#!/bin/bash
# Device call 22 (fourteenth session). Serving now folds each LLM layer's two RMSNorm weights into
# the kernels they feed (`llama.fold_norms`, `LlamaConfig.folded_norms`) and gives each paired ViT
# tower its own GELU on its own slice instead of a select between both: the working tree (.perf)
# with a profile at 2 images, the tree before it (.perf_alt, 021d914) in the same call, the PyTorch
# peer's 2-image forward, 1 and 4 images, and last three XLA option variants at 2 images: Triton
# GEMMs off, cuDNN GEMM fusions on (level 2), Triton GEMMs for any fusion they support.
# Prepare: rm -rf .perf .perf_alt && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ && rm -rf .perf/benchmarks/results \
#   && git archive 021d914 vla_jax benchmarks configs experiments | tar -x -C .perf_alt && rm -rf .perf_alt/benchmarks/results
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
step variants 280 $infer --images 2 --variant notriton=xla_gpu_enable_triton_gemm:false \
  --variant cudnn_gemm=xla_gpu_cudnn_gemm_fusion_level:2 --variant triton_any=xla_gpu_triton_gemm_any:true \
  --out $R/infer_variants.json
