# Sourced by the device calls: the environment, `step NAME LIMIT_S CMD...` (runs CMD under a time
# limit, logs to $OUT/r/NAME.log, prints its result lines) and `pack` (every log and JSON so far in
# $OUT/results.tar.gz, so a call cut short still returns what it measured).
set -u
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD TF_CPP_MIN_LOG_LEVEL=2
R=$OUT/r; mkdir -p $R
pack() { tar czf $OUT/results.tar.gz -C $OUT r; }
step() { local name=$1 limit=$2; shift 2; echo "=== $name $(date +%T)"; local t0=$SECONDS
  timeout $limit "$@" > $R/$name.log 2>&1; echo "rc=$? ${name} $((SECONDS-t0))s" | tee -a $R/summary.txt
  grep -aE "^(peer|infer|train|bf16|largest|sim|parameters|plan|paired|attention)" $R/$name.log; tail -2 $R/$name.log; pack; }
# `profiled_infer LIMIT_S CMD...`: the step "infer", CMD (a bench_infer command line) with a perfetto
# profile and the serving programs' optimised HLO dumped, both kept in $R (infer_trace.json.gz,
# predict_<program>_after_optimizations.txt.gz) for benchmarks/trace_summary.py.
profiled_infer() { local limit=$1; shift
  rm -rf /tmp/prof /tmp/dump  # a warm machine keeps an earlier call's files
  step infer $limit env XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_module_re=jit_predict --xla_dump_hlo_as_text" \
    "$@" --profile /tmp/prof --out $R/infer.json
  local f h m; f=$(find /tmp/prof -name "*.trace.json.gz" | head -1); [ -n "$f" ] && cp "$f" $R/infer_trace.json.gz
  for m in condition encode decode; do
    h=$(ls /tmp/dump/*jit_predict_${m}.*after_optimizations.txt 2>/dev/null | sort | head -1)
    [ -n "$h" ] && gzip -c "$h" > $R/predict_${m}_after_optimizations.txt.gz
  done
  pack; }
# Both frameworks get the device memory of an 80 GB H100 (JAX's 0.94 of 79.6 GiB), also on an H200.
CAP_GIB=74.8
MEM_FRACTION=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1 | awk -v cap=$CAP_GIB '{f = cap * 1024 / $1; print (f > 0.94 ? 0.94 : f)}')
nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm,power.limit,driver_version --format=csv > $R/gpu.txt
cat $R/gpu.txt
