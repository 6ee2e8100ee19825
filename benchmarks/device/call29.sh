#!/bin/bash
# Device call 29 (twentieth session): XLA's GEMM options no earlier call tried, each compiled as a
# `bench_infer --variant` of the committed serving programs at 2 images, in the process that times
# the base (chunks checked against the base program's). Call 24's profile of the paired ViTs: each
# block's MLP-down product is a split-K Triton GEMM (`gemm_fusion_dot`, the 4352-wide contraction
# split in two, f32 halves added by the next fusion) at ~375 TFLOP/s, 28 us of the block's ~136,
# where cuBLAS runs its other products at 470-520; and the GELU between the MLP's products is a
# kernel of its own (`loop_select_fusion`, 14 us). So, options of jaxlib 0.10.2's DebugOptions (the
# device's 0.11.2 refuses a renamed one with an error the JSON records): split-K forced to 1 (no
# split), the second GEMM fusion pass (`gemm_fusion_v2`), priority fusion of hero-less fusions into
# Triton ones, and the autotuner run after fusion (which times fused GEMMs with their epilogues).
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call29.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step gemm_options 400 $infer --images 2 \
  --variant no_split_k=xla_gpu_experimental_force_split_k:1 \
  --variant gemm_fusion_v2=xla_gpu_experimental_gemm_fusion_v2:true \
  --variant heroless_triton=xla_gpu_experimental_enable_triton_heroless_priority_fusion:true \
  --variant autotune_post_fusion=xla_gpu_experimental_autotune_post_fusion:true \
  --out $R/gemm_options.json
