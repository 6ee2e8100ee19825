#!/bin/bash
# Device call 28 (prepared in the twentieth session, extended in the twenty-first; no machine could
# be started in either; ran in the twenty-second on an H200, cut at 600 s in step 5:
# benchmarks/results/2026-12-15_h200_session22/call28/, docs/PERFORMANCE.md): commit
# 45fd9a7 moves the LLM's rotary embedding and the q/k/v split into `pallas_attention`'s kernel
# (it reads each head where the fused projection wrote them and turns q and k as it loads them;
# call 24's profile had a layer's two rotary fusions and the value slice at ~13 us between the
# projection and the kernel, ~0.43 ms a 2-image call). It passed the CPU suite (Pallas'
# interpreter) but was never compiled for a GPU, so `main` went back to the kernel of e0414cb; this
# call decides. Run from that commit's tree (.perf_rotary, this script copied in), against the
# committed tree (.perf); in order of need (a call cut short by its time limit returns what its
# finished steps measured; each step's results are packed as it ends):
# 1. the change's serving path at 2 images, profiled (trace and optimised HLO kept for trace_summary);
# 2. the committed tree, the same command;
# 3. the paired encoders alone (`bench_levers --levers paired_vits`: one after the other against
#    paired, in one process) on the committed tree and on commit 01e59bb (the twenty-first session:
#    each tower's GELU on its own slice, concatenated, where the committed code selects between both
#    forms computed everywhere, 13.7 us a paired block in call 24); the separate encoders are the
#    same code in both trees, so the paired / separate ratios compare the two;
# 4. GEMM options no earlier call tried, as variants in one process with the committed tree's base
#    (chunks checked against the base program's): split-K forced to 1 (call 24: each paired-ViT
#    block's MLP-down product is a split-K Triton GEMM at ~375 TFLOP/s, 28 us of ~136), the second
#    GEMM fusion pass, priority fusion of hero-less fusions into Triton ones, the autotuner run
#    after fusion;
# 5. the training figures of issue 9 on the committed tree (calls 19-21 measured the thirteenth
#    session's): LoRA r=32 at batch 6 with 2 images, the `paper` size's remat policy, then the
#    PyTorch peer's (as call 19);
# 6. the change's attention step alone (`bench_levers --levers attention` of 45fd9a7: 32 calls
#    chained from the fused projection's output, cuDNN's after XLA's split and rotary, the kernel at
#    each tiling; on Hopper also JAX's Mosaic-GPU flash kernel plain causal at 768 tokens against
#    cuDNN's causal at 768);
# 7. 4 images at batch 6 on the committed tree (as call 21).
# Prepare: rm -rf .perf .perf_rotary .perf_gelu && mkdir -p .perf .perf_rotary .perf_gelu \
#   && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && git archive 45fd9a7 vla_jax benchmarks configs experiments | tar -x -C .perf_rotary \
#   && git archive 01e59bb vla_jax benchmarks configs experiments | tar -x -C .perf_gelu \
#   && rm -rf .perf*/benchmarks/results && cp benchmarks/device/call28.sh .perf_rotary/benchmarks/device/
# run(command="cd .perf_rotary && bash benchmarks/device/call28.sh", carry=[".perf", ".perf_rotary", ".perf_gelu"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
# `in_tree DIR NAME LIMIT_S CMD...`: the step NAME, CMD run in the tree ../DIR.
in_tree() { local dir=$1 name=$2 limit=$3; shift 3; step $name $limit bash -c "cd ../$dir && PYTHONPATH=\$PWD $*"; }
committed() { in_tree .perf "$@"; }
profiled_infer 150 $infer --images 2
committed committed 120 $infer --images 2 --out $R/committed.json
vits="python3 -m benchmarks.bench_levers --levers paired_vits --images 2 --iters 100"
committed vits_committed 100 $vits --out $R/vits_committed.json
in_tree .perf_gelu vits_gelu 100 $vits --out $R/vits_gelu.json
committed gemm_options 240 $infer --images 2 \
  --variant no_split_k=xla_gpu_experimental_force_split_k:1 \
  --variant gemm_fusion_v2=xla_gpu_experimental_gemm_fusion_v2:true \
  --variant heroless_triton=xla_gpu_experimental_enable_triton_heroless_priority_fusion:true \
  --variant autotune_post_fusion=xla_gpu_experimental_autotune_post_fusion:true --out $R/gemm_options.json
train="env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --size paper \
  --scan-layers --attention cudnn --vit-attention xla --remat-policy nothing_saveable"
committed train 200 $train --images 2 --iters 5 --warmup 2 --out $R/train.json
step peer_train 120 python3 -m benchmarks.bench_peer_torch --size paper --images --train-images 2 --out $R/peer_train.json
step attention 120 python3 -m benchmarks.bench_levers --levers attention --out $R/attention.json
committed train4 200 $train --images 4 --iters 3 --warmup 1 --out $R/train4.json
