#!/bin/bash
# Device call 23 (fourteenth session): three XLA option variants of the serving programs at 2
# images, each compiled in the same process as the tree's own (0ae415f, call22.sh's .perf):
# Triton GEMMs off, cuDNN GEMM fusions on (level 2), Triton GEMMs for any fusion they support.
# Prepare: as call22.sh (.perf only). run(command="cd .perf && bash benchmarks/device/call23.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
step variants 400 python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50 --images 2 \
  --variant notriton=xla_gpu_enable_triton_gemm:false --variant cudnn_gemm=xla_gpu_cudnn_gemm_fusion_level:2 \
  --variant triton_any=xla_gpu_triton_gemm_any:true --out $R/infer_variants.json
