#!/usr/bin/env bash
# Camera frames, A/B (docs/benchmarks.md, "Camera frames"): two sea-serve binaries on the real
# photographs of bench/photos.sh (640x480, 1280x720, 1920x1080) and the 640x480 one as a raw
# rgb8 frame, sea-tiny over HTTP, default options (top-1 heatmap as PNG at the image size).
# Each round measures the raw ceiling (vision model alone, batch 16), then A, then B, then
# the ceiling again, so each ratio divides by the ceiling measured beside it: on this shared
# machine the ceiling alone moved 286 <-> 453 images/s within an hour.
#   bench/frames.sh OLD_BINARY NEW_BINARY [OUT_DIR]
#   SEA_BENCH_ROUNDS=2 SEA_BENCH_SECONDS=6 bench/frames.sh ...
set -euo pipefail
cd "$(dirname "$0")/.."
A=$1 B=$2 OUT=${3:-docs/benchmarks}
ROUNDS=${SEA_BENCH_ROUNDS:-2}
SECONDS_PER=${SEA_BENCH_SECONDS:-6}
THREADS=${SEA_BENCH_THREADS:-$(nproc)}
./scripts/setup-ort.sh
./scripts/setup-venv.sh
PY=$PWD/.venv/bin/python
cargo build --profile perf -p sea-bench --bins
BENCH=target/perf/sea-bench
PHOTOS=$(./bench/photos.sh)
RAW=$(mktemp --suffix .rgb)
$PY -c "import sys; from PIL import Image; open(sys.argv[2], 'wb').write(Image.open(sys.argv[1]).convert('RGB').tobytes())" \
  "$PHOTOS/cups-640x480.jpg" "$RAW"
mkdir -p "$OUT"
LOAD=$OUT/frames-load.csv CEIL=$OUT/frames-ceiling.csv STAGES=$OUT/frames-stages.csv
echo "round,binary,system,model,protocol,concurrency,requests,errors,throughput_rps,p50_ms,p90_ms,p99_ms,server_cpu_cores,peak_rss_mb" > "$LOAD"
echo "round,system,model,batch,latency_ms_p50,latency_ms_p99,images_per_s" > "$CEIL"
echo "round,binary,label,image,preprocess_ms,queue_ms,inference_ms,postprocess_ms,answer_bytes,coverage" > "$STAGES"
. scripts/sea-ready.sh
LOG=$(mktemp)
trap 'rm -f "$RAW" "$LOG"' EXIT
ceiling() {
  "$BENCH" ceiling --model models/sea-tiny --threads "$THREADS" --seconds "$SECONDS_PER" --batches 16 \
    --width 8 --height 8 --label raw-ort | tail -n +2 | sed "s/^/$1,/" >> "$CEIL"
}
for round in $(seq "$ROUNDS"); do
  ceiling "$round"
  for side in A B; do
    bin=$A; [[ $side == B ]] && bin=$B
    SEA_LOG_FORMAT=json "$bin" serve --model models/sea-tiny --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
      --intra-threads "$THREADS" --max-batch-size 16 --max-queue-size 256 2> "$LOG" &
    pid=$!
    sea_ready $pid "$LOG"
    for photo in "$PHOTOS"/*.jpg; do
      "$BENCH" load --url http://$http/v1/affordance --protocol http --image "$photo" --concurrency 1,16 \
        --seconds "$SECONDS_PER" --pid $pid --label sea-serve --model-label "$(basename "$photo" .jpg)" \
        | tail -n +2 | sed "s/^/$round,$side,/" >> "$LOAD"
    done
    "$BENCH" load --url "http://$http/v1/affordance?pixel_format=rgb8&width=640&height=480" --protocol http \
      --content-type application/octet-stream --image "$RAW" --concurrency 1,16 --seconds "$SECONDS_PER" --pid $pid \
      --label sea-serve --model-label cups-640x480-raw-rgb8 | tail -n +2 | sed "s/^/$round,$side,/" >> "$LOAD"
    $PY bench/stages.py http://$http/v1/affordance "$PHOTOS"/*.jpg --n 30 --label default \
      | tail -n +2 | sed "s/^/$round,$side,/" >> "$STAGES"
    kill -TERM $pid; wait $pid || true
  done
  ceiling "$round"
done
$PY - "$LOAD" "$CEIL" "$STAGES" <<'PYEOF'
import csv, sys, statistics as st, collections
load, ceil, stages = (list(csv.DictReader(open(p))) for p in sys.argv[1:4])
c = collections.defaultdict(list)
for r in ceil:
    c[r["round"]].append(float(r["images_per_s"]))
print("| input | binary | req/s at 16 | ceiling beside it | ratio | p50 at 1 ms | p99 at 16 ms | preprocess / inference / postprocess ms |")
print("|---|---|---|---|---|---|---|---|")
acc = collections.defaultdict(list)
for r in load:
    acc[(r["model"], r["binary"], r["concurrency"])].append(r)
stg = collections.defaultdict(list)
for r in stages:
    stg[(r["image"], r["binary"])].append(r)
for model in dict.fromkeys(r["model"] for r in load):
    for b in ("A", "B"):
        hi, lo = acc[(model, b, "16")], acc[(model, b, "1")]
        rps = st.mean(float(r["throughput_rps"]) for r in hi)
        ratio = st.mean(float(r["throughput_rps"]) / st.mean(c[r["round"]]) for r in hi)
        ce = st.mean(st.mean(c[r["round"]]) for r in hi)
        s = stg.get((model, b))
        s = " / ".join(f'{st.mean(float(x[k]) for x in s):.2f}' for k in ("preprocess_ms", "inference_ms", "postprocess_ms")) if s else "(no decode)"
        print(f"| {model} | {b} | {rps:.1f} | {ce:.0f} | {ratio:.2f} | {st.mean(float(r['p50_ms']) for r in lo):.2f} "
              f"| {st.mean(float(r['p99_ms']) for r in hi):.1f} | {s} |")
PYEOF
