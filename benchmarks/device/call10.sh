#!/bin/bash
# Device call 10 (sixth session): the 2-image predict of this tree (patch embeddings as a product,
# SigLIP's MLP zero-widened to 4352, the last LLM layer on the action block only, cuDNN LayerNorm)
# with a profile and two XLA option variants in the same process (cuDNN LayerNorm off; concurrent
# CUDA-graph regions on); the session-5 tree (`base/`, 6084cb7) in its own process; then 1 and 4
# images.
# Prepare: rm -rf .perf && mkdir -p .perf/base && cp -r vla_jax benchmarks configs experiments .perf/ &&
#          git archive 6084cb7 vla_jax benchmarks configs experiments | tar -x -C .perf/base
# run(command="cd .perf && bash benchmarks/device/call10.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step infer_new 200 $infer --images 2 --profile /tmp/prof --out $R/infer_new.json \
  --variant no_cudnn_ln=xla_gpu_enable_cudnn_layer_norm:false \
  --variant concurrent=xla_gpu_graph_enable_concurrent_region:true
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
pack
step infer_base 110 bash -c "cd base && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_base.json"
step infer_14 150 $infer --images 1 4 --out $R/infer_14.json
