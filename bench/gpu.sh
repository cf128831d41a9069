#!/usr/bin/env bash
# The GPU benchmark (docs/benchmarks.md, "GPU"): on a machine with one NVIDIA GPU, for
# sea-tiny, sea-base fp32 and sea-base fp16, the raw ONNX Runtime ceiling (the vision network
# alone, batch 1-64) and sea-serve over HTTP and gRPC (1-128 concurrent clients, a real
# 1280x720 photograph), then a second gRPC run with --max-queue-delay-us 2000 to see where
# waiting for a batch pays; CSVs, summary.md (ratios to the ceiling, p50 at 1 against raw
# batch 1, server CPU cores per 1,000 requests/s) and plots in $SEA_BENCH_OUT.
#
# It needs nothing from a network. Prepare beforehand, where crates, wheels and packages can
# be fetched, and carry the results (all ignored paths):
#   cargo build --profile perf -p sea-serve -p sea-bench --bins     # target/perf/
#   scripts/setup-ort.sh --gpu                                       # .ort-gpu/
#   bench/photos.sh                                                  # target/bench-photos/
#   (cd models && ../.venv/bin/python -m sea.export --random-init --config base --fp16 \
#      --out build/sea-base)                                         # speed does not depend on weights
# The CUDA 13 runtime, cuBLAS, cuFFT and cuDNN 9 must be findable (docs/deploy.md).
#
#   bench/gpu.sh                                    # about 7 minutes
#   SEA_BENCH_DEVICE=cpu SEA_BENCH_ORT_LIB=.ort/libonnxruntime.so SEA_BENCH_MODELS=tiny \
#     SEA_BENCH_SECONDS=1 bench/gpu.sh              # a dry run of the plumbing on a CPU
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/sea-ready.sh
DEVICE=${SEA_BENCH_DEVICE:-cuda}
ORT_LIB=${SEA_BENCH_ORT_LIB:-.ort-gpu/libonnxruntime.so}
SECONDS_PER=${SEA_BENCH_SECONDS:-3}
BATCHES=${SEA_BENCH_BATCHES:-1,2,4,8,16,32,64}
LEVELS=${SEA_BENCH_LEVELS:-1,2,4,8,16,32,64,128}
MODELS=${SEA_BENCH_MODELS:-tiny base base-fp16}
PHOTO=${SEA_BENCH_PHOTO:-target/bench-photos/cups-1280x720.jpg}
OUT=${SEA_BENCH_OUT:-docs/benchmarks/gpu}
BIN=${SEA_BENCH_BIN:-target/perf}
declare -A DIRS=([tiny]=models/sea-tiny [base]=models/build/sea-base [base-fp16]=models/build/sea-base)
declare -A FILES=([tiny]=vision [base]=vision [base-fp16]=vision_fp16)

missing=()
for f in "$BIN/sea-serve" "$BIN/sea-bench" "$ORT_LIB" "$PHOTO"; do [[ -e $f ]] || missing+=("$f"); done
for m in $MODELS; do [[ -f ${DIRS[$m]}/manifest.json ]] || missing+=("${DIRS[$m]}/manifest.json"); done
if [[ ${#missing[@]} -gt 0 ]]; then
  echo "bench/gpu.sh: missing ${missing[*]} (prepare them as this script's header says)" >&2
  exit 1
fi
if [[ $DEVICE != cpu ]]; then
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader >&2
fi
mkdir -p "$OUT"
{
  echo "date: $(date -u +%FT%TZ)"
  echo "device: $DEVICE"
  [[ $DEVICE == cpu ]] || nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  [[ $DEVICE == cpu ]] || nvidia-smi | grep -o 'CUDA Version: [0-9.]*' || true
  echo "cpu: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
  echo "photo: $PHOTO"
} > "$OUT/machine.txt"
serve() {  # serve MODEL DELAY_US: starts sea-serve in the background, sets $pid, $http and $grpc
  local m=$1
  SEA_LOG_FORMAT=json "$BIN/sea-serve" serve --model "${DIRS[$m]}" --vision-file "${FILES[$m]}" \
    --device "$DEVICE" --ort-lib "$ORT_LIB" --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
    --max-batch-size 64 --max-queue-size 512 --max-queue-delay-us "$2" 2>"$OUT/$m-server.log" &
  pid=$!
  sea_ready $pid "$OUT/$m-server.log" 90
}
load() {  # load PROTOCOL URL LABEL MODEL
  "$BIN/sea-bench" load --protocol "$1" --url "$2" --image "$PHOTO" --concurrency "$LEVELS" \
    --seconds "$SECONDS_PER" --pid "$pid" --label "$3" --model-label "$4"
}
: > "$OUT/ceiling.csv"; : > "$OUT/load.csv"
for m in $MODELS; do
  echo "== $m: raw ONNX Runtime ceiling on $DEVICE" >&2
  "$BIN/sea-bench" ceiling --model "${DIRS[$m]}" --vision-file "${FILES[$m]}" --device "$DEVICE" \
    --ort-lib "$ORT_LIB" --batches "$BATCHES" --seconds "$SECONDS_PER" --model-only --label raw-ort |
    sed "s/^raw-ort,[^,]*,/raw-ort,$m,/" >> "$OUT/ceiling.csv"
  echo "== $m: sea-serve on $DEVICE" >&2
  serve "$m" 0
  load http "http://$http/v1/affordance" sea-serve "$m" >> "$OUT/load.csv"
  load grpc "http://$grpc" sea-serve "$m" >> "$OUT/load.csv"
  kill -TERM $pid; wait $pid || true
  serve "$m" 2000
  load grpc "http://$grpc" sea-serve-delay-2ms "$m" >> "$OUT/load.csv"
  kill -TERM $pid; wait $pid || true
done
for f in ceiling load; do
  awk 'NR==1 || !/^system,/' "$OUT/$f.csv" > "$OUT/$f.tmp" && mv "$OUT/$f.tmp" "$OUT/$f.csv"
done
PY=${SEA_BENCH_PYTHON:-$(command -v python3)}
if "$PY" -c "import matplotlib" 2>/dev/null; then
  "$PY" bench/report.py "$OUT"
else
  echo "bench/gpu.sh: no matplotlib here; CSVs are in $OUT (make the report elsewhere: bench/report.py $OUT)" >&2
fi
