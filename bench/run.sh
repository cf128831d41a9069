#!/usr/bin/env bash
# The whole benchmark in one run (docs/benchmarks.md): for each model, the raw ONNX Runtime
# ceiling, sea-serve over HTTP and gRPC, and the Python FastAPI baseline, driven by the same
# closed-loop load generator with the same 640x480 JPEG; then the plot and ratio tables.
#   bench/run.sh                 # sea-tiny, sea-base fp32, sea-base int8
#   SEA_BENCH_MODELS=tiny bench/run.sh
#   SEA_BENCH_SECONDS=10 bench/run.sh
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup-ort.sh
./scripts/setup-venv.sh
PY=$PWD/.venv/bin/python
SECONDS_PER=${SEA_BENCH_SECONDS:-8}
LEVELS=${SEA_BENCH_LEVELS:-1,2,4,8,16,32}
THREADS=${SEA_BENCH_THREADS:-$(nproc)}
OUT=docs/benchmarks
mkdir -p "$OUT"
cargo build --profile perf -p sea-serve -p sea-bench --bins
BIN=target/perf
# The request image: a real 640x480 JPEG (a synthetic scene from the bundle, upscaled).
IMG=$(mktemp --suffix .jpg)
$PY - "$IMG" <<'PYEOF'
import sys
from PIL import Image
Image.open("models/sea-tiny/golden/case0.jpg").convert("RGB").resize((640, 480), Image.BICUBIC).save(sys.argv[1], quality=90)
PYEOF
if [[ ! -f models/build/sea-base/manifest.json ]]; then
  (cd models && $PY -m sea.export --random-init --config base --int8 --out build/sea-base)
fi
declare -A DIRS=([tiny]=models/sea-tiny [base]=models/build/sea-base [base-int8]=models/build/sea-base)
declare -A FILES=([tiny]=vision [base]=vision [base-int8]=vision_int8)
MODELS=${SEA_BENCH_MODELS:-tiny base base-int8}
# sea-serve binds port 0 and reports it (scripts/sea-ready.sh); the Python baseline keeps a
# fixed port (uvicorn does not report a bound port 0).
. scripts/sea-ready.sh
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
wait_ready() { for _ in $(seq 600); do curl -sf "$1" >/dev/null && return 0; sleep 0.1; done; echo "not ready: $1" >&2; return 1; }
for m in $MODELS; do
  : > "$OUT/$m-ceiling.csv"; : > "$OUT/$m-load.csv"
  dir=${DIRS[$m]}; vf=${FILES[$m]}
  echo "== $m: raw ONNX Runtime ceiling" >&2
  $BIN/sea-bench ceiling --model "$dir" --vision-file "$vf" --threads "$THREADS" --seconds "$SECONDS_PER" --label raw-ort | sed "s/,sea-[a-z]*,/,$m,/" >> "$OUT/$m-ceiling.csv"
  echo "== $m: sea-serve" >&2
  SEA_LOG_FORMAT=json $BIN/sea-serve serve --model "$dir" --vision-file "$vf" --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
    --intra-threads "$THREADS" --max-batch-size 16 --max-queue-size 256 2> "$LOG" &
  pid=$!
  sea_ready $pid "$LOG"
  $BIN/sea-bench load --url http://$http/v1/affordance --protocol http --image "$IMG" --concurrency "$LEVELS" --seconds "$SECONDS_PER" --pid $pid --label sea-serve --model-label "$m" >> "$OUT/$m-load.csv"
  $BIN/sea-bench load --url http://$grpc --protocol grpc --image "$IMG" --concurrency "$LEVELS" --seconds "$SECONDS_PER" --pid $pid --label sea-serve --model-label "$m" >> "$OUT/$m-load.csv"
  kill -TERM $pid; wait $pid || true
  echo "== $m: Python baseline" >&2
  SEA_MODEL=$dir SEA_VISION_FILE=$vf SEA_INTRA_THREADS=$THREADS $PY -m uvicorn server:app --app-dir bench/python_baseline \
    --host 127.0.0.1 --port 18090 --log-level warning &
  pid=$!
  wait_ready http://127.0.0.1:18090/readyz
  $BIN/sea-bench load --url http://127.0.0.1:18090/v1/affordance --protocol http --image "$IMG" --concurrency "$LEVELS" --seconds "$SECONDS_PER" --pid $pid --label python-fastapi --model-label "$m" >> "$OUT/$m-load.csv"
  kill -TERM $pid; wait $pid || true
done
rm -f "$IMG"
# Real photographs at camera resolutions (bench/photos.sh), sea-tiny over HTTP: throughput
# and latency at concurrency 1 and 16, the raw ceiling at each photo's heatmap size, and the
# server's own per-stage times one request at a time.
if [[ " $MODELS " == *" tiny "* ]]; then
  PHOTOS=$(./bench/photos.sh)
  : > "$OUT/photos-load.csv"; : > "$OUT/photos-stages.csv"; : > "$OUT/photos-ceiling.csv"
  for res in 640x480 1280x720 1920x1080; do
    $BIN/sea-bench ceiling --model models/sea-tiny --threads "$THREADS" --seconds "$SECONDS_PER" --batches 1,16 \
      --width "${res%x*}" --height "${res#*x}" --label "raw-ort-$res" >> "$OUT/photos-ceiling.csv"
  done
  SEA_LOG_FORMAT=json $BIN/sea-serve serve --model models/sea-tiny --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
    --intra-threads "$THREADS" --max-batch-size 16 --max-queue-size 256 2> "$LOG" &
  pid=$!
  sea_ready $pid "$LOG"
  for photo in "$PHOTOS"/*.jpg; do
    name=$(basename "$photo" .jpg)
    $BIN/sea-bench load --url http://$http/v1/affordance --protocol http --image "$photo" --concurrency 1,16 \
      --seconds "$SECONDS_PER" --pid $pid --label sea-serve --model-label "tiny/$name" >> "$OUT/photos-load.csv"
  done
  # The same 640x480 photo as a raw rgb8 frame (no JPEG decode).
  RAW=$(mktemp --suffix .rgb)
  $PY -c "import sys; from PIL import Image; open(sys.argv[2], 'wb').write(Image.open(sys.argv[1]).convert('RGB').tobytes())" \
    "$PHOTOS/cups-640x480.jpg" "$RAW"
  $BIN/sea-bench load --url "http://$http/v1/affordance?pixel_format=rgb8&width=640&height=480" --protocol http \
    --content-type application/octet-stream --image "$RAW" --concurrency 1,16 \
    --seconds "$SECONDS_PER" --pid $pid --label sea-serve --model-label "tiny/cups-640x480-raw-rgb8" >> "$OUT/photos-load.csv"
  rm -f "$RAW"
  $PY bench/stages.py http://$http/v1/affordance "$PHOTOS"/*.jpg --label default >> "$OUT/photos-stages.csv"
  $PY bench/stages.py http://$http/v1/affordance "$PHOTOS"/*.jpg --label heatmap_size=grid \
    --query '?heatmap_size=grid' | tail -n +2 >> "$OUT/photos-stages.csv"
  kill -TERM $pid; wait $pid || true
  for f in photos-load photos-ceiling; do
    awk 'NR==1 || !/^system,/' "$OUT/$f.csv" > "$OUT/$f.tmp" && mv "$OUT/$f.tmp" "$OUT/$f.csv"
  done
fi
# Per-model files (a run of some models keeps the others' results), merged with one header.
for f in ceiling load; do
  cat $(ls "$OUT"/{tiny,base,base-int8}-$f.csv 2>/dev/null) | awk 'NR==1 || !/^system,/' > "$OUT/$f.csv"
done
$PY bench/report.py "$OUT"
