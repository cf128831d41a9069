#!/usr/bin/env bash
# Answer cost (docs/benchmarks.md, "Answer cost"): what a whole answer costs on real
# photographs at camera resolutions (bench/photos.sh: 640x480, 1280x720, 1920x1080), sea-tiny,
# against the minimum work any JPEG-in server must do, measured in the same run:
#   floor    Pillow's libjpeg-turbo decode at sea-serve's DCT scale + the same antialiased
#            bilinear resize + the float tensor, one core per image (bench/floor.py);
#   model    the vision network alone in ONNX Runtime at its best batch (sea-bench ceiling
#            --model-only), before and after the servers;
#   ceiling  = 1 / (floor / cores + 1 / model images/s): images/s if the machine did nothing else.
# Per binary (A/B: each one given; default the perf build of this checkout), on port 0:
#   load     req/s and latency at 1 and 16 connections, default options and heatmap_size=grid;
#   stages   the server's own stage times, one request at a time, answer bytes and top-1
#            coverage, at default options, β 0.3 / 0.9, heatmaps=all with top_k 5, and grid;
#   stream   a 30 fps gRPC PredictStream of each 1920x1080 photograph (150 frames): p50 / p99
#            latency at default options and with grid (bench/stream.py).
# CSVs go to OUT_DIR (docs/benchmarks/answer); the summary table to stdout.
#   bench/answer.sh [OUT_DIR] [BINARY...]
#   SEA_BENCH_SECONDS=6 bench/answer.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/benchmarks/answer}
shift || true
SECONDS_PER=${SEA_BENCH_SECONDS:-6}
CORES=$(nproc)
./scripts/setup-ort.sh
./scripts/setup-test-venv.sh
PY=$PWD/.venv-test/bin/python
cargo build --profile perf -p sea-serve -p sea-bench --bins
BENCH=target/perf/sea-bench
BINARIES=("$@")
((${#BINARIES[@]})) || BINARIES=(target/perf/sea-serve)
PHOTOS=$(./bench/photos.sh)
. scripts/sea-ready.sh
mkdir -p "$OUT"
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
MODEL=$OUT/model.csv FLOOR=$OUT/floor.csv LOAD=$OUT/load.csv STAGES=$OUT/stages.csv STREAM=$OUT/stream.csv
echo "when,system,model,batch,latency_ms_p50,latency_ms_p99,images_per_s" > "$MODEL"
echo "binary,system,model,protocol,concurrency,requests,errors,throughput_rps,p50_ms,p90_ms,p99_ms,server_cpu_cores,peak_rss_mb" > "$LOAD"
echo "binary,label,image,preprocess_ms,queue_ms,inference_ms,postprocess_ms,answer_bytes,coverage" > "$STAGES"
echo "binary,label,image,fps,frames,errors,p50_ms,p99_ms" > "$STREAM"
model() {
  "$BENCH" ceiling --model models/sea-tiny --threads "$CORES" --seconds "$SECONDS_PER" --batches 1,4,16 \
    --model-only --label raw-ort | tail -n +2 | sed "s/^/$1,/" >> "$MODEL"
}
model before
$PY bench/floor.py models/sea-tiny "$PHOTOS"/*.jpg > "$FLOOR"
for i in "${!BINARIES[@]}"; do
  bin=${BINARIES[$i]} side=$(printf "\\x$(printf %x $((65 + i)))") # A, B, ...
  SEA_LOG_FORMAT=json "$bin" serve --model models/sea-tiny --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
    --intra-threads "$CORES" --max-batch-size 16 --max-queue-size 256 2> "$LOG" &
  pid=$!
  sea_ready $pid "$LOG"
  for photo in "$PHOTOS"/*.jpg; do
    for q in "" "?heatmap_size=grid"; do
      "$BENCH" load --url "http://$http/v1/affordance$q" --protocol http --image "$photo" --concurrency 1,16 \
        --seconds "$SECONDS_PER" --pid $pid --label "sea-serve${q:+ grid}" --model-label "$(basename "$photo" .jpg)" \
        | tail -n +2 | sed "s/^/$side,/" >> "$LOAD"
    done
  done
  for q in "default|" "beta 0.3|?threshold=0.3" "beta 0.9|?threshold=0.9" "all top 5|?heatmaps=all&top_k=5" "grid|?heatmap_size=grid"; do
    $PY bench/stages.py "http://$http/v1/affordance" "$PHOTOS"/*.jpg --n 30 --label "${q%%|*}" --query "${q#*|}" \
      | tail -n +2 | sed "s/^/$side,/" >> "$STAGES"
  done
  for photo in "$PHOTOS"/*-1920x1080.jpg; do
    for size in "" grid; do
      $PY bench/stream.py "$grpc" "$photo" --frames 150 --fps 30 --heatmap-size "$size" --label "${size:-default}" \
        | sed "s/^/$side,/" >> "$STREAM"
    done
  done
  kill -TERM $pid
  wait $pid || true
done
model after
$PY bench/answer_report.py "$OUT" "$CORES"
