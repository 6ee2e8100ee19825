#!/bin/bash
# Device call 27 (prepared in the eighteenth session, widened in the nineteenth): call 26 found that
# jaxlib 0.11.2 refuses the value names `NEVER_UPDATE` / `CAPTURE_CMD_NEVER_UPDATE` of
# `xla_gpu_command_buffer_update_mode` (0.10.2's names; upstream XLA now documents `SKIP_TEMP` and
# `SKIP_PROFILED`). This call reads two command-buffer enums from the device jaxlib's own embedded
# proto descriptor (each serialized EnumDescriptorProto: its value names and numbers): the update
# mode (fixed virtual addresses, so the CUDA graph is not updated each call) and the scheduling mode
# (`CONCURRENT` / `CONCURRENT_REGIONS`: independent kernels of a graph may overlap). It times every
# non-default value of both as a `bench_infer --variant` of the working tree's serving programs at
# 2 images, in the process that times the base (chunks checked against the base program's), and
# the last update mode with `CONCURRENT_REGIONS` together, `xla_gpu_enable_command_buffer_va_remapping`
# (a switch of 0.10.2's options), and, for scale, the program without
# command buffers (`xla_gpu_enable_command_buffer` empty: every kernel launched from the host);
# then the PyTorch peer at 2 images with 50 calls (call 26's 30 spread over 41-73 ms on an H200).
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call27.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
python3 - > $R/command_buffer_enums.txt <<'PY'
import pathlib, sys, jaxlib
root = pathlib.Path(jaxlib.__file__).parent.parent
libraries = sorted(f for pattern in ("jaxlib/**/*.so", "jax_cuda*/**/*.so") for f in root.glob(pattern))
for option, enum in (("xla_gpu_command_buffer_update_mode", b"CommandBufferUpdateMode"),
                     ("xla_gpu_command_buffer_scheduling_mode", b"CommandBufferSchedulingMode")):
    for library in libraries:
        data = library.read_bytes()
        at = data.find(b"\n" + bytes([len(enum)]) + enum + b"\x12")  # EnumDescriptorProto: name, values
        if at < 0:
            continue
        pos = at + 2 + len(enum)
        while data[pos] == 0x12:  # EnumValueDescriptorProto: name (field 1), number (field 2)
            size = data[pos + 1]; entry = data[pos + 2:pos + 2 + size]; pos += 2 + size
            print(option, entry[2:2 + entry[1]].decode(), entry[3 + entry[1]])
        print(library, enum.decode(), file=sys.stderr)
        break
PY
cat $R/command_buffer_enums.txt
# In the order of what they could give back, so a call cut short has measured the likeliest first.
variants="" update_last=""
while read option value number; do
  [ "$option" = xla_gpu_command_buffer_update_mode ] && [ "$number" != 0 ] && update_last=$value \
    && variants="$variants --variant update_$value=$option:$value"
done < $R/command_buffer_enums.txt
variants="$variants --variant no_command_buffers=xla_gpu_enable_command_buffer:"
for value in CONCURRENT_REGIONS CONCURRENT; do
  grep -q "^xla_gpu_command_buffer_scheduling_mode $value " $R/command_buffer_enums.txt \
    && variants="$variants --variant schedule_$value=xla_gpu_command_buffer_scheduling_mode:$value"
done
variants="$variants --variant va_remapping=xla_gpu_enable_command_buffer_va_remapping:true"
[ -n "$update_last" ] && grep -q " CONCURRENT_REGIONS " $R/command_buffer_enums.txt && variants="$variants \
  --variant both=xla_gpu_command_buffer_update_mode:$update_last,xla_gpu_command_buffer_scheduling_mode:CONCURRENT_REGIONS"
echo "variants:$variants"
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step command_buffers 400 $infer --images 2 $variants --out $R/command_buffers.json
step peer 60 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images --iters 50 --out $R/peer.json
