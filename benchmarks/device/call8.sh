#!/bin/bash
# Device call 8 (sixth session): the micro-measurements of bench_levers (LLM attention with the VLA
# mask vs split into a causal prefix call and an action call; host cost per argument buffer;
# stacked kernels sliced in the program); the 2-image predict of this tree (patch embeddings as a
# product) with XLA option variants in the same process and its optimised HLO dumped; the previous
# commit's predict (`base/`) in its own process.
# Prepare: rm -rf .perf && mkdir -p .perf/base && cp -r vla_jax benchmarks configs experiments .perf/ &&
#          git archive BASE vla_jax benchmarks configs experiments | tar -x -C .perf/base
# run(command="cd .perf && bash benchmarks/device/call8.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
step levers 150 python3 -m benchmarks.bench_levers --out $R/levers.json
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step infer_variants 330 env XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_module_re=jit_predict --xla_dump_hlo_as_text" \
  $infer --images 2 --out $R/infer_variants.json \
  --variant concurrent=xla_gpu_graph_enable_concurrent_region:true \
  --variant cudnn_ln=xla_gpu_enable_cudnn_layer_norm:true \
  --variant triton_norm=xla_gpu_experimental_enable_triton_softmax_priority_fusion:true \
  --variant block_level=xla_gpu_experimental_enable_fusion_block_level_rewriter:true \
  --variant triton_mof=xla_gpu_unsupported_enable_triton_multi_output_fusion:true
f=$(ls /tmp/dump/*jit_predict*after_optimizations.txt 2>/dev/null | sort | head -1)
[ -n "$f" ] && gzip -c "$f" > $R/predict_after_optimizations.txt.gz
pack
step infer_base 110 bash -c "cd base && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_base.json"
