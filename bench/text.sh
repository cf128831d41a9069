#!/usr/bin/env bash
# The extra latency of an intent query with `text` (docs/benchmarks.md): one client at a
# time (concurrency 1), a 1280x720 photograph (bench/photos.sh), per model: no text; text
# served from the cache (the same text every request); text encoded every request
# (`--text-cache-size 0`, i.e. cold). Also the text encoder's own time per run, from /metrics.
#   bench/text.sh                      # sea-tiny and sea-base (CLIP text encoder)
#   SEA_BENCH_MODELS=tiny bench/text.sh
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup-ort.sh
SECONDS_PER=${SEA_BENCH_SECONDS:-8}
THREADS=${SEA_BENCH_THREADS:-$(nproc)}
OUT=docs/benchmarks
mkdir -p "$OUT"
cargo build --profile perf -p sea-serve -p sea-bench --bins
BIN=target/perf
# A real photograph at a camera resolution (bench/photos.sh), not a synthetic scene.
IMG=$(./bench/photos.sh)/cups-1280x720.jpg
declare -A DIRS=([tiny]=models/sea-tiny [base]=models/build/sea-base)
MODELS=${SEA_BENCH_MODELS:-tiny base}
TEXT="I%20will%20hold%20the%20knife"   # words sea-tiny's vocabulary knows
. scripts/sea-ready.sh
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
# A metric's value, summed over its series (model-path families carry {model,version}).
metric() { curl -s "http://$http/metrics" | awk -v k="$1" '{n = $1; sub(/\{.*/, "", n)} n == k {t += $2} END {print t + 0}'; }
CSV=$OUT/text-query.csv
echo "model,case,errors,latency_ms_p50,latency_ms_p99,req_per_s,encoder_ms_per_run" > "$CSV"
for m in $MODELS; do
  dir=${DIRS[$m]}
  for cache in 1024 0; do
    SEA_LOG_FORMAT=json $BIN/sea-serve serve --model "$dir" --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
      --intra-threads "$THREADS" --text-cache-size $cache 2> "$LOG" &
    pid=$!
    sea_ready $pid "$LOG"
    URL=http://$http/v1/affordance
    cases=("no-text|$URL")
    if [[ $cache == 0 ]]; then cases=("text-cold|$URL?text=$TEXT"); else cases+=("text-cached|$URL?text=$TEXT"); fi
    for c in "${cases[@]}"; do
      name=${c%%|*}; url=${c#*|}
      row=$($BIN/sea-bench load --url "$url" --protocol http --image "$IMG" --concurrency 1 \
        --seconds "$SECONDS_PER" --label "$name" --model-label "$m" | tail -1)
      # sea-bench's CSV: system,model,protocol,concurrency,requests,errors,rps,p50,p90,p99,...
      enc=""
      if [[ $name == text-cold ]]; then
        enc=$(awk -v s="$(metric sea_text_encode_duration_seconds_sum)" -v n="$(metric sea_text_encode_duration_seconds_count)" 'BEGIN {printf "%.2f", 1000 * s / n}')
      fi
      echo "$row" | awk -F, -v m="$m" -v c="$name" -v e="$enc" 'NR == 1 {printf "%s,%s,%s,%s,%s,%s,%s\n", m, c, $6, $8, $10, $7, e}' >> "$CSV"
    done
    kill -TERM $pid; wait $pid || true
  done
done
cat "$CSV"
