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
#   && cp benchmarks/device/*.sh .perf/benchmarks/device/
# run(command="cd .perf && bash benchmarks/device/call22.sh", carry=[".perf", ".perf_alt"]).
source benchmarks/device/infer_ab.sh
