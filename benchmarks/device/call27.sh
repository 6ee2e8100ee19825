#!/bin/bash
# Device call 27 (eighteenth session): call 26 found that jaxlib 0.11.2 refuses the value names
# `NEVER_UPDATE` / `CAPTURE_CMD_NEVER_UPDATE` of `xla_gpu_command_buffer_update_mode` (0.10.2's
# names). This call reads the option's enum from the device jaxlib's own embedded proto descriptor
# (the serialized `CommandBufferUpdateMode` enum: its value names and numbers), times every
# non-default value as a `bench_infer --variant` of the working tree's serving programs at
# 2 images, by name and by number, in the process that times the base (chunks checked against the
# base program's), then the PyTorch peer at 2 images with 50 calls (call 26's 30 spread over
# 41-73 ms on an H200).
# Prepare: rm -rf .perf && mkdir -p .perf && cp -r vla_jax benchmarks configs experiments .perf/ \
#   && rm -rf .perf/benchmarks/results
# run(command="cd .perf && bash benchmarks/device/call27.sh", carry=[".perf"]).
source benchmarks/device/steps.sh
python3 - > $R/update_modes.txt <<'PY'
import pathlib, sys, jaxlib
name = b"CommandBufferUpdateMode"
root = pathlib.Path(jaxlib.__file__).parent.parent
for so in sorted(f for pattern in ("jaxlib/**/*.so", "jax_cuda*/**/*.so") for f in root.glob(pattern)):
    data = so.read_bytes()
    at = data.find(b"\n" + bytes([len(name)]) + name + b"\x12")  # EnumDescriptorProto: name, values
    if at < 0:
        continue
    pos, values = at + 2 + len(name), []
    while data[pos] == 0x12:  # EnumValueDescriptorProto: name (field 1), number (field 2)
        size = data[pos + 1]; entry = data[pos + 2:pos + 2 + size]; pos += 2 + size
        values.append((entry[2:2 + entry[1]].decode(), entry[3 + entry[1]]))
    print(so, file=sys.stderr)
    for value, number in values:
        print(value, number)
    break
PY
cat $R/update_modes.txt
variants=""
while read value number; do
  [ "$number" = 0 ] && continue
  # by name, and by number (in case this jaxlib's option parser takes an enum's number)
  variants="$variants --variant m$number=xla_gpu_command_buffer_update_mode:$value"
  variants="$variants --variant n$number=xla_gpu_command_buffer_update_mode:$number"
done < $R/update_modes.txt
echo "variants:$variants"
infer="python3 -m benchmarks.bench_infer --size paper --attention cudnn --warmup 5 --iters 50"
step update_modes 260 $infer --images 2 $variants --out $R/update_modes.json
step peer 60 python3 -m benchmarks.bench_peer_torch --size paper --images 2 --train-images --iters 50 --out $R/peer.json
