#!/bin/bash
# Device call 18 (twelfth session). Serving now pairs the two ViTs (`vla_jax.models.paired_vits`:
# DINOv2 zero-padded to SigLIP's width and tokens, each of their 23 shared blocks one batched
# product): the committed tree (.perf) with a profile at 2 images, the tree before it (.perf_alt,
# f5bdfc0: the ViTs one after the other) in the same call, the PyTorch peer's 2-image forward, 1 and
# 4 images. (A first version that also held the training step and the pairing's micro-measurement
# ran 505 s of device time and was taken back before it returned; this one fits what was left.)
# Prepare: rm -rf .perf .perf_alt && mkdir -p .perf .perf_alt \
#   && cp -r vla_jax benchmarks configs experiments .perf/ && rm -rf .perf/benchmarks/results \
#   && git archive f5bdfc0 vla_jax benchmarks configs experiments | tar -x -C .perf_alt && rm -rf .perf_alt/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call18.sh", carry=[".perf", ".perf_alt"]).
source benchmarks/device/infer_ab.sh
