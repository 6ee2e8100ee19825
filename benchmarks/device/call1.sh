#!/bin/bash
# Device call 1, the goals' figures in one call: the PyTorch peer (batch-1 inference at 1, 2 and 4
# images; LoRA training at batch 6 with 2 and 4 images), then ours: training at batch 6 with 2 and
# 4 images (scanned LLM layers with remat, cuDNN attention in the LLM, XLA's in the ViTs) with
# the trainer's loop, then inference at 2, 1 and 4 images with a profile. Both frameworks get an
# 80 GB card's memory (steps.sh). Run from a copy of vla_jax/, benchmarks/, configs/, experiments/
# in .perf/ of the checkout the device tool sends:
# run(command="cd .perf && bash benchmarks/device/call1.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
python3 -c "import jax, flax, optax, torch, transformers, timm, peft; print(jax.__version__, flax.__version__, optax.__version__, torch.__version__, transformers.__version__, timm.__version__, peft.__version__, jax.devices())" >> $R/gpu.txt 2>&1
step peer 110 python3 -m benchmarks.bench_peer_torch --size paper --images 2 1 4 --train-images 2 4 --iters 20 --train-iters 6 --warmup 2 --memory-gib $CAP_GIB --out $R/peer.json
step train 330 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --compile-cache /tmp/jaxcache --size paper --images 2 4 --scan-layers --attention cudnn --vit-attention xla --remat-policy ${REMAT:-nothing_saveable} --iters 6 --warmup 2 --loop-steps 20 --out $R/train.json
step infer 140 python3 -m benchmarks.bench_infer --compile-cache /tmp/jaxcache --size paper --attention cudnn --warmup 3 --iters 20 --images 2 1 4 --profile /tmp/prof --out $R/infer.json
f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
pack
