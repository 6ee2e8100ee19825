#!/bin/bash
# Device call 25 (fifteenth session; reordered in the sixteenth, most needed first, to fit its
# device time): the working tree (.perf: the LLM on `pallas_attention`'s kernel, 64 x 64 tiles) at
# 2, 1 and 4 images, the PyTorch peer's forward at 1, 2 and 4 images, the action tests on the GPU,
# then call 24's 2-image A/B again: the committed tree before the kernel (.perf_alt, c32112b: the
# LLM on cuDNN's kernel, the mask a bias), the working tree at 2 images once more, and the working
# tree with 128 x 128 tiles and 8 warps (.perf_t, the fastest tiling in call 24's micro-measurement).
# Prepare: rm -rf .perf .perf_alt .perf_t && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ && rm -rf .perf/benchmarks/results \
#   && git archive c32112b vla_jax benchmarks configs experiments | tar -x -C .perf_alt \
#   && rm -rf .perf_alt/benchmarks/results && cp -r .perf .perf_t \
#   && sed -i 's/    block_q: int = 64/    block_q: int = 128/; s/    block_k: int = 64/    block_k: int = 128/; s/    num_warps: int = 4/    num_warps: int = 8/' \
#      .perf_t/vla_jax/models/pallas_attention.py
# run(command="cd .perf && bash benchmarks/device/call25.sh", carry=[".perf", ".perf_alt", ".perf_t"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
in_tree() { step $1 120 bash -c "cd ../$2 && PYTHONPATH=\$PWD $infer --images 2 --out $R/$1.json"; }
step own 200 bash -c "cd ../.perf && PYTHONPATH=\$PWD $infer --images 2 1 4 --out $R/own.json"
step peer 100 python3 -m benchmarks.bench_peer_torch --size paper --images 1 2 4 --train-images --out $R/peer.json
# The action codec, normaliser, loss and metric tests on the GPU (the PCA products' TF32 fix of
# the first session, not run on a GPU since).
step gpu_tests 150 bash -c "cd .. && JAX_PLATFORMS=cuda PYTHONPATH=\$PWD python3 -m pytest -q -n0 -p no:cacheprovider \
  tests/test_codec.py tests/test_rotation.py tests/test_normalize.py tests/test_losses.py tests/test_metrics.py"
in_tree alt .perf_alt
in_tree own_again .perf
in_tree t128 .perf_t
