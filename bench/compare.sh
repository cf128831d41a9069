#!/usr/bin/env bash
# A/B check of two sea-serve binaries on this machine, under the same load generator, image
# and flags as bench/run.sh (sea-tiny): rounds alternate A, B, A, B... so drift in the
# machine's load hits both alike. Used to show a change costs no throughput or latency.
#   bench/compare.sh OLD_BINARY NEW_BINARY [OUT.csv]
#   SEA_BENCH_ROUNDS=3 SEA_BENCH_SECONDS=8 SEA_BENCH_LEVELS=1,8,32 bench/compare.sh ...
#   SEA_BENCH_BIN=path/to/sea-bench skips building the load generator.
set -euo pipefail
cd "$(dirname "$0")/.."
A=$1 B=$2 OUT=${3:-docs/benchmarks/compare.csv}
ROUNDS=${SEA_BENCH_ROUNDS:-3}
SECONDS_PER=${SEA_BENCH_SECONDS:-8}
LEVELS=${SEA_BENCH_LEVELS:-1,8,32}
THREADS=${SEA_BENCH_THREADS:-$(nproc)}
./scripts/setup-ort.sh
./scripts/setup-venv.sh
BENCH=${SEA_BENCH_BIN:-target/perf/sea-bench}
[[ -n ${SEA_BENCH_BIN:-} ]] || cargo build --profile perf -p sea-bench --bins
IMG=$(mktemp --suffix .jpg)
LOG=$(mktemp)
trap 'rm -f "$IMG" "$LOG"' EXIT
# The request image of bench/run.sh: a synthetic scene from the bundle, upscaled to 640x480.
.venv/bin/python - "$IMG" <<'PYEOF'
import sys
from PIL import Image
Image.open("models/sea-tiny/golden/case0.jpg").convert("RGB").resize((640, 480), Image.BICUBIC).save(sys.argv[1], quality=90)
PYEOF
. scripts/sea-ready.sh
echo "round,binary,system,model,protocol,concurrency,requests,errors,throughput_rps,p50_ms,p90_ms,p99_ms,server_cpu_cores,peak_rss_mb" > "$OUT"
for round in $(seq "$ROUNDS"); do
  for side in A B; do
    bin=$A; [[ $side == B ]] && bin=$B
    SEA_LOG_FORMAT=json "$bin" serve --model models/sea-tiny --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
      --intra-threads "$THREADS" --max-batch-size 16 --max-queue-size 256 2> "$LOG" &
    pid=$!
    sea_ready $pid "$LOG"
    for proto in http grpc; do
      url=http://$http/v1/affordance; [[ $proto == grpc ]] && url=http://$grpc
      "$BENCH" load --url "$url" --protocol "$proto" --image "$IMG" --concurrency "$LEVELS" \
        --seconds "$SECONDS_PER" --pid $pid --label sea-serve --model-label tiny | tail -n +2 | sed "s/^/$round,$side,/" >> "$OUT"
    done
    kill -TERM $pid; wait $pid || true
  done
done
# Means over rounds, per binary, protocol and concurrency.
python3 - "$OUT" <<'PYEOF'
import csv, sys, collections
rows = list(csv.DictReader(open(sys.argv[1])))
acc = collections.defaultdict(list)
for r in rows:
    acc[(r["protocol"], int(r["concurrency"]), r["binary"])].append(r)
print("protocol,concurrency,binary,rounds,throughput_rps,p50_ms,p99_ms")
for (proto, n, b), rs in sorted(acc.items()):
    mean = lambda k: sum(float(r[k]) for r in rs) / len(rs)
    print(f"{proto},{n},{b},{len(rs)},{mean('throughput_rps'):.1f},{mean('p50_ms'):.2f},{mean('p99_ms'):.2f}")
PYEOF
