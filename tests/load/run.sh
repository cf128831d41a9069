#!/usr/bin/env bash
# Overload, soak and graceful-shutdown tests against a real sea-serve (perf profile: release
# without LTO) on loopback, bounded in requests and time. Results: tests/load/results/*.csv,
# summarised in docs/reliability.md.
#
#   tests/load/run.sh [capacity|overload|soak|shutdown|idle|all]     (default: all)
#   SOAK_SECONDS=600 (default) OVERLOAD_SECONDS=30 (default)
#   SERVER_ARGS="--max-queue-size 16" SUFFIX=-queue16   extra server flags, results file suffix
set -euo pipefail
cd "$(dirname "$0")/../.."
what=${1:-all}
SOAK_SECONDS=${SOAK_SECONDS:-600}
OVERLOAD_SECONDS=${OVERLOAD_SECONDS:-30}
IMG=models/sea-tiny/golden/case0.jpg
OUT=tests/load/results
SUFFIX=${SUFFIX:-}
read -r -a EXTRA <<< "${SERVER_ARGS:-}"
mkdir -p "$OUT"

./scripts/setup-ort.sh >/dev/null
cargo build --profile perf --bin sea-serve
cargo build --profile perf -p sea-bench
BIN=target/perf/sea-serve BENCH=target/perf/sea-bench

# Each server binds port 0 and reports its addresses (scripts/sea-ready.sh) as $HTTP and
# $GRPC; its log joins $OUT/server$SUFFIX.log when it stops.
. scripts/sea-ready.sh
PID= HTTP= GRPC=
LOG=$(mktemp)
start() {
  "$BIN" serve --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 --log-format json "${EXTRA[@]}" "$@" 2>"$LOG" &
  PID=$!
  sea_ready "$PID" "$LOG" 30 || exit 1
  HTTP=$http GRPC=$grpc
}
stop() { kill -TERM "$PID" 2>/dev/null || true; wait "$PID" || true; cat "$LOG" >> "$OUT/server$SUFFIX.log"; }
trap 'kill -9 $PID 2>/dev/null || true; rm -f "$LOG"' EXIT

capacity() {
  # Closed loop, 16 clients, 10 s: the sustainable rate of this machine.
  "$BENCH" load --url "http://$HTTP/v1/affordance" --image "$IMG" --concurrency 16 --seconds 10 \
    --pid "$PID" --label capacity > "$OUT/capacity$SUFFIX.csv"
  awk -F, 'NR==2 {printf "%d\n", $7}' "$OUT/capacity$SUFFIX.csv"
}

: > "$OUT/server$SUFFIX.log"
start
CAP=$(capacity)
echo "capacity: $CAP requests/s (HTTP, closed loop, 16 clients)"
[[ $what == capacity ]] && { stop; exit 0; }

if [[ $what == overload || $what == all ]]; then
  {
    "$BENCH" open --url "http://$HTTP/v1/affordance" --image "$IMG" --rate $((CAP * 8 / 10)) --seconds 10 \
      --interval 5 --pid "$PID" --label baseline-80pct-http | tail -n +1
    for proto in http grpc; do
      url="http://$HTTP/v1/affordance"; [[ $proto == grpc ]] && url="http://$GRPC"
      "$BENCH" open --protocol $proto --url "$url" --image "$IMG" --rate $((CAP * 4)) --seconds "$OVERLOAD_SECONDS" \
        --interval 5 --pid "$PID" --label "overload-4x-$proto" | tail -n +2
      "$BENCH" open --protocol $proto --url "$url" --image "$IMG" --rate $((CAP / 2)) --seconds 10 \
        --interval 2 --pid "$PID" --label "recovery-50pct-$proto" | tail -n +2
    done
  } | tee "$OUT/overload$SUFFIX.csv"
fi

if [[ $what == soak || $what == all ]]; then
  "$BENCH" open --url "http://$HTTP/v1/affordance" --image "$IMG" --rate $((CAP * 8 / 10)) \
    --seconds "$SOAK_SECONDS" --interval 60 --pid "$PID" --label soak-80pct-http | tee "$OUT/soak$SUFFIX.csv"
fi
stop

if [[ $what == shutdown || $what == all ]]; then
  start --drain-timeout-s 10
  t0=$(date +%s.%N)
  "$BENCH" open --url "http://$HTTP/v1/affordance" --image "$IMG" --rate $((CAP * 8 / 10)) --seconds 8 \
    --interval 2 --pid "$PID" --sigterm-after 4 --ready-url "http://$HTTP/readyz" --label shutdown \
    2> >(tee "$OUT/shutdown$SUFFIX.txt" >&2) | tee "$OUT/shutdown$SUFFIX.csv" &
  LOAD=$!
  rc=0; wait "$PID" || rc=$?
  t1=$(date +%s.%N)
  wait "$LOAD"
  echo "server exit status $rc, $(echo "$t1 - $t0 - 4" | bc) s after SIGTERM" | tee -a "$OUT/shutdown$SUFFIX.txt"
  [[ $rc == 0 ]] || { echo "server did not exit 0" >&2; exit 1; }
fi

if [[ $what == idle || $what == all ]]; then
  # 10,000 idle connections at the connection limit (tests/load/idle.py).
  python3 tests/load/idle.py "$BIN" "$OUT/idle$SUFFIX.csv"
fi
