#!/bin/bash
# Device call 26 (seventeenth session): XLA runtime options no earlier call tried, each compiled
# as a --variant of the working tree's serving programs in the process that times the base, at 2
# images: Programmatic Dependent Launch (`xla_gpu_enable_pdl`: a kernel's launch overlaps the tail
# of the one before it), command buffers recorded once and replayed without updates
# (`xla_gpu_command_buffer_update_mode`: NEVER_UPDATE remaps every buffer allocation to fixed
# virtual addresses, CAPTURE_CMD_NEVER_UPDATE the library calls' only), both together; then the
# PyTorch peer at 2 images; in a third process, Triton's warp specialisation and temporary buffers
# in their own colour; and the first process's options at 1 and 4 images. Every variant's
# chunks of two alternated observations are compared with the base program's (`agreement_chunks`).
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call26.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
runtime="--variant pdl=xla_gpu_enable_pdl:true --variant noupdate=xla_gpu_command_buffer_update_mode:NEVER_UPDATE \
  --variant capture_noupdate=xla_gpu_command_buffer_update_mode:CAPTURE_CMD_NEVER_UPDATE \
  --variant pdl_noupdate=xla_gpu_enable_pdl:true,xla_gpu_command_buffer_update_mode:NEVER_UPDATE"
step runtime 220 $infer --images 2 $runtime --out $R/runtime.json
step peer 60 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images --out $R/peer.json
step kernels 150 $infer --images 2 --variant warp_specialization=xla_gpu_experimental_enable_triton_warp_specialization:true \
  --variant temp_colour=xla_gpu_temp_buffer_use_separate_color:true --out $R/kernels.json
step runtime_1_4 230 $infer --images 1 4 $runtime --out $R/runtime_1_4.json
