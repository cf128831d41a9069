#!/usr/bin/env bash
# CPU profile of sea-serve under load (perf + inferno): where a served request's CPU goes.
# Writes docs/benchmarks/flamegraph-<model>-http.svg and prints the CPU share per library
# and the top symbols. Installs linux-perf (apt) and inferno (cargo) when missing.
#   bench/profile.sh [models/sea-tiny] [concurrency]
#   SEA_PROFILE_IMAGE=target/bench-photos/autumn-1920x1080.jpg bench/profile.sh   # a photo
#     (bench/photos.sh); the flamegraph is then flamegraph-<model>-http-<photo>.svg
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/sea-tiny}
CONC=${2:-16}
command -v perf >/dev/null || apt-get install -y -q linux-perf
command -v inferno-flamegraph >/dev/null || cargo install inferno --locked
./scripts/setup-ort.sh
cargo build --profile perf -p sea-serve -p sea-bench --bins
name=$(basename "$MODEL")
IMG=$(mktemp --suffix .jpg)
if [[ -n ${SEA_PROFILE_IMAGE:-} ]]; then
  cp "$SEA_PROFILE_IMAGE" "$IMG"
  name="$name-http-$(basename "$SEA_PROFILE_IMAGE" .jpg)"
else
  name="$name-http"
  .venv/bin/python - "$IMG" <<'PYEOF'
import sys
from PIL import Image
Image.open("models/sea-tiny/golden/case0.jpg").convert("RGB").resize((640, 480), Image.BICUBIC).save(sys.argv[1], quality=90)
PYEOF
fi
. scripts/sea-ready.sh
log=$(mktemp)
SEA_LOG_FORMAT=json target/perf/sea-serve serve --model "$MODEL" --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
  --max-batch-size 16 2> "$log" &
pid=$!
sea_ready $pid "$log"
target/perf/sea-bench load --url http://$http/v1/affordance --image "$IMG" --concurrency "$CONC" --seconds 14 --label sea-serve >/dev/null &
load=$!
sleep 3
data=$(mktemp)
perf record -q -F 299 --call-graph dwarf,32768 -p $pid -o "$data" -- sleep 8 2>/dev/null
wait $load
kill -TERM $pid; wait $pid || true
report=$(mktemp)
perf report -i "$data" --no-children --sort dso --stdio -g none > "$report" 2>/dev/null
grep -E '^ +[0-9]' "$report" | head -8 || true
echo
perf report -i "$data" --no-children --sort dso,symbol --stdio -g none > "$report" 2>/dev/null
grep -E '^ +[0-9]' "$report" | head -25 || true
rm -f "$report"
perf script -i "$data" 2>/dev/null | inferno-collapse-perf | inferno-flamegraph --title "sea-serve $name, HTTP, $CONC clients" > "docs/benchmarks/flamegraph-$name.svg"
rm -f "$data" "$IMG" "$log"
echo "wrote docs/benchmarks/flamegraph-$name.svg"
