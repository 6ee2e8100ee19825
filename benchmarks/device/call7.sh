#!/bin/bash
# Device call 7 (fifth session): the 2-image inference call with the serving layouts of this
# commit (each LLM layer's q/k/v and gate/up as one product, each ViT's FiLM as one product in the
# activation dtype) against the previous commit's code (`base/`, from `git archive`), each in its
# own process of the same call; then 1 / 2 / 4 images with a profile, cuBLASLt's epilogues
# (`--xla_gpu_enable_cublaslt=true`, off by default).
# Prepare: rm -rf .perf && mkdir -p .perf/base && cp -r vla_jax benchmarks configs experiments .perf/ &&
#          git archive BASE vla_jax benchmarks configs experiments | tar -x -C .perf/base
# run(command="cd .perf && bash benchmarks/device/call7.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --compile-cache /tmp/jaxcache --size paper --attention cudnn --warmup 5 --iters 50"
step infer_new 100 $infer --images 2 --out $R/infer_new.json
step infer_base 100 bash -c "cd base && PYTHONPATH=\$PWD $infer --images 2 --out $R/infer_base.json"
step infer_all 170 $infer --images 2 1 4 --profile /tmp/prof --out $R/infer_all.json
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
step infer_cublaslt 90 env XLA_FLAGS=--xla_gpu_enable_cublaslt=true $infer --images 2 --out $R/infer_cublaslt.json
pack
