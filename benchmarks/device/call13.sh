#!/bin/bash
# Device call 13 (seventh session), one call for what is left of the budget. SigLIP now runs as its
# own call annotated for GPU stream 1 (`ViTConfig.gpu_stream`, set by `inference_config`) so that
# XLA may run it beside DINOv2. One process, the program's optimised HLO dumped: 2, 1 and 4 images
# with XLA's stream annotation off (the call is then only not inlined), a profile at 2; at 2 images
# only, variants with the annotation on, on with concurrent CUDA-graph regions,
# with legacy cuBLAS instead of cuBLASLt (the LLM's fused qkv / gate-up products and every cuDNN
# attention are preceded by a Memset node and a 2-5 us wait, ~0.8 ms a call in call 10's profile).
# Then the PyTorch peer's forward at 1, 2 and 4 images. (A first run of this call, 13a, failed in
# its first step on jax 0.11's compute_on API; its peer and base (725bb17) steps ran.)
# Ran at 99f1404; the annotation was reverted after it (no gain). To rerun:
# Prepare: rm -rf .perf13 && mkdir -p .perf13 && git archive 99f1404 vla_jax benchmarks configs experiments | tar -x -C .perf13
# run(command="cd .perf13 && bash benchmarks/device/call13.sh", carry=[".perf13"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
rm -rf /tmp/prof /tmp/dump  # a warm machine keeps an earlier call's files
step infer 330 env XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_module_re=jit_predict --xla_dump_hlo_as_text" \
  $infer --images 2 1 4 --profile /tmp/prof --out $R/infer.json --variant-images 2 \
  --variant streams=xla_gpu_experimental_stream_annotation:true \
  --variant streams_concurrent=xla_gpu_experimental_stream_annotation:true,xla_gpu_graph_enable_concurrent_region:true \
  --variant cublas_legacy=xla_gpu_enable_cublaslt:false
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
h=$(ls /tmp/dump/*jit_predict*after_optimizations.txt 2>/dev/null | sort | head -1)
[ -n "$h" ] && gzip -c "$h" > $R/predict_after_optimizations.txt.gz
[ -n "$f" ] && [ -n "$h" ] && python3 benchmarks/trace_summary.py $R/infer_trace.json.gz --hlo $R/predict_after_optimizations.txt.gz \
  --infer-json $R/infer.json > $R/trace_summary.txt 2>&1; tail -12 $R/trace_summary.txt
pack
step peer 90 python3 -m benchmarks.bench_peer_torch --size paper --images 1 2 4 --train-images --out $R/peer.json
