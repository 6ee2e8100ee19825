#!/bin/bash
# Device call 1, training: the PyTorch peer's LoRA training (2 and 4 images at batch 6, and its
# 2-image inference), then ours at batch 6 with 2 and 4 images (scanned LLM layers with remat,
# cuDNN attention in the LLM, XLA's in the ViTs), the trainer's loop, the largest 2-image batch.
# Run from a copy of vla_jax/, benchmarks/, configs/, experiments/ in .perf/ of the checkout the device
# tool sends: run(command="cd .perf && bash benchmarks/device/call1.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
python3 -c "import jax, flax, optax, torch, transformers, timm, peft; print(jax.__version__, flax.__version__, optax.__version__, torch.__version__, transformers.__version__, timm.__version__, peft.__version__, jax.devices())" >> $R/gpu.txt 2>&1
step peer 110 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images 2 4 --iters 15 --train-iters 6 --warmup 2 --memory-gib $CAP_GIB --out $R/peer.json
step train 420 env XLA_PYTHON_CLIENT_MEM_FRACTION=$MEM_FRACTION python3 -m benchmarks.bench_train --compile-cache /tmp/jaxcache --size paper --images 2 4 --scan-layers --attention cudnn --vit-attention xla --remat-policy ${REMAT:-nothing_saveable} --iters 6 --warmup 2 --loop-steps 30 --fit 2 --fit-probe 24 --out $R/train.json
pack
