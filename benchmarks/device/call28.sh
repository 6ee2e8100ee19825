#!/bin/bash
# Device call 28 (twentieth session): the LLM's attention kernel now reads q/k/v where the fused
# projection wrote them and applies the rotary embedding itself (`pallas_attention`; call 24's
# profile had a layer's two rotary fusions and the value slice at ~13 us between the projection and
# the kernel). In order of need (a call cut short by its time limit returns what its finished steps
# measured; each step's results are packed as it ends):
# 1. the serving path at 2 images, profiled (its trace and optimised HLO kept for trace_summary);
# 2. the tree before the kernel change (.perf_alt, e0414cb), the same command;
# 3. GEMM options no earlier call tried, as variants in one process with the base (chunks checked
#    against the base program's): split-K forced to 1 (call 24: each paired-ViT block's MLP-down
#    product is a split-K Triton GEMM at ~375 TFLOP/s, 28 us of ~136), the second GEMM fusion
#    pass, priority fusion of hero-less fusions into Triton ones, the autotuner run after fusion;
# 4. the training figures of issue 9 on this tree (calls 19-21 measured the thirteenth session's):
#    LoRA r=32 at batch 6 with 2 images, the `paper` size's remat policy, then the PyTorch peer's
#    (as call 19);
# 5. the attention step alone (`bench_levers --levers attention`, 32 calls chained, every variant
#    from the fused projection's output: cuDNN's after XLA's split and rotary, the kernel at each
#    tiling; on Hopper also JAX's Mosaic-GPU flash kernel plain causal at 768 tokens against
#    cuDNN's causal at 768);
# 6. 4 images at batch 6 (as call 21).
# Prepare: rm -rf .perf .perf_alt && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ && rm -rf .perf/benchmarks/results \
#   && git archive e0414cb vla_jax benchmarks configs experiments | tar -x -C .perf_alt \
#   && rm -rf .perf_alt/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call28.sh", carry=[".perf", ".perf_alt"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
in_tree() { step $1 120 bash -c "cd ../$2 && PYTHONPATH=\$PWD $infer --images 2 --out $R/$1.json"; }
profiled_infer 150 $infer --images 2
in_tree alt .perf_alt
step gemm_options 240 $infer --images 2 \
  --variant no_split_k=xla_gpu_experimental_force_split_k:1 \
  --variant gemm_fusion_v2=xla_gpu_experimental_gemm_fusion_v2:true \
  --variant heroless_triton=xla_gpu_experimental_enable_triton_heroless_priority_fusion:true \
  --variant autotune_post_fusion=xla_gpu_experimental_autotune_post_fusion:true --out $R/gemm_options.json
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable"
step train 200 $train --images 2 --iters 5 --warmup 2 --out $R/train.json
step peer_train 120 python3 -m benchmarks.bench_peer_torch --size paper --images --train-images 2 --out $R/peer_train.json
step attention 120 python3 -m benchmarks.bench_levers --levers attention --out $R/attention.json
step train4 200 $train --images 4 --iters 3 --warmup 1 --out $R/train4.json
