#!/usr/bin/env bash
# A fleet on one server (docs/benchmarks.md, "A fleet on one server"): a robot's 30 fps gRPC
# PredictStream of a real 640x480 photograph at priority level 1 beside a bulk OIP REST flood
# of a real 1920x1080 photograph at level 2 (closed loop, SEA_BENCH_FLOOD clients: more than
# the server can do), sea-tiny, perf build, default options otherwise. One server per case,
# in this order each round, so every case is measured beside the others:
#   alone        the stream, no flood (the baseline its p99 is held to)
#   levels       stream at level 1 + flood at level 2 (two levels, the default: level 2's
#                decodes and maps at nice 10, level 1's frames stop level 2's batch computing)
#   levels-nopreempt  the same with --preempt false (a frame waits for that batch)
#   lower-instance    levels with --lower-priority-instance (level 2 on an instance of its
#                own whose ONNX Runtime threads run at nice 10; nothing is preempted)
#   lower-instance-nice19  the same with --lower-priority-nice 19
#   levels-nice0 the same with --lower-priority-nice 0 (every level's CPU work at the
#                process's priority)
#   one-level    the same with --priority-levels 1 (everything shares one queue)
#   bulk-b1      levels, level 2 in batches of one (--queue-policy 2:max_batch_size=1)
#   bulk-b2      levels, level 2 in batches of at most two
#   bulk-b1-nice19  bulk-b1 with --lower-priority-nice 19
#   bulk-b1-nice0   bulk-b1 with --lower-priority-nice 0
#   bulk-b1-nice19-nopreempt  bulk-b1-nice19 with --preempt false
#   *-nospin     alone, levels, levels-nice0 and bulk-b1-nice19 with --ort-spinning false
#                (and levels-nospin-nopreempt: levels-nospin with --preempt false)
#   flood-only, flood-only-nice0, flood-only-lower-instance  the flood alone, no stream
#                (what levels, or a lower-levels instance, cost a bulk job)
#   levels-b1    levels, batches of one and level 2 holding one queue place, waiting
#                (--max-batch-size 1 --queue-policy 2:max_queue_size=1,when_full=wait)
#   alone+rec    the stream alone with --record (sample 1.0)
#   levels+rec   stream + flood with --record (sample 1.0)
# Each row: the stream's p50/p99 and errors (frames refused), the flood's throughput, and
# the batches level 1 stopped (sea_preempted_batches_total).
#   bench/fleet.sh [OUT_DIR]
#   SEA_BENCH_ROUNDS=2 SEA_BENCH_FRAMES=300 SEA_BENCH_FLOOD=8 bench/fleet.sh
#   SEA_BENCH_CASES="alone levels bulk-b1" bench/fleet.sh   (only these cases)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/benchmarks}
ROUNDS=${SEA_BENCH_ROUNDS:-2}
FRAMES=${SEA_BENCH_FRAMES:-300}
FLOOD=${SEA_BENCH_FLOOD:-8}
CASES=${SEA_BENCH_CASES:-}
./scripts/setup-ort.sh
./scripts/setup-test-venv.sh
PY=$PWD/.venv-test/bin/python
cargo build --profile perf -p sea-serve -p sea-bench --bins
BIN=target/perf
PHOTOS=$(./bench/photos.sh)
CAMERA=$PHOTOS/cups-640x480.jpg BULK=$PHOTOS/autumn-1920x1080.jpg
mkdir -p "$OUT"
CSV=$OUT/fleet.csv
echo "round,case,fps,frames,stream_errors,stream_p50_ms,stream_p99_ms,flood_rps,flood_errors,records_written,records_dropped,record_mb,preempted_batches" > "$CSV"
. scripts/sea-ready.sh
LOG=$(mktemp) REC=$(mktemp -d) FLOOD_OUT=$(mktemp)
trap 'rm -rf "$LOG" "$REC" "$FLOOD_OUT"' EXIT
seconds=$(( FRAMES / 30 + 4 ))
run_case() { # round case flood(none|LEVEL, 0: asks none) server-flags...
  local round=$1 name=$2 flood=$3
  shift 3
  [[ -z $CASES || " $CASES " == *" $name "* ]] || return 0
  rm -rf "${REC:?}"/*
  SEA_LOG_FORMAT=json $BIN/sea-serve serve --model models/sea-tiny --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
    "$@" 2> "$LOG" &
  local pid=$!
  sea_ready $pid "$LOG"
  local fpid=""
  : > "$FLOOD_OUT"
  if [[ $flood != none ]]; then
    # Starts at once; its 1 s warm-up passes before the stream's first measured frame.
    $BIN/sea-bench load --protocol oip --url "http://$http/v2/models/sea-tiny/infer" --priority "$flood" \
      --image "$BULK" --concurrency "$FLOOD" --seconds "$seconds" --label flood > "$FLOOD_OUT" &
    fpid=$!
    sleep 1.5
  fi
  local s="$name,,,,,,"
  if [[ $name != flood-only* ]]; then
    s=$($PY bench/stream.py "$grpc" "$CAMERA" --frames "$FRAMES" --fps 30 --priority 1 --label "$name" | tail -1)
  fi
  [[ -n $fpid ]] && wait $fpid
  local rps="" ferr=""
  if [[ -s $FLOOD_OUT ]]; then
    rps=$(tail -1 "$FLOOD_OUT" | cut -d, -f7) ferr=$(tail -1 "$FLOOD_OUT" | cut -d, -f6)
  fi
  local metrics written dropped mb preempted
  metrics=$(curl -fs "http://$http/metrics")
  written=$(echo "$metrics" | sed -n 's/^sea_records_total{result="written"} //p')
  dropped=$(echo "$metrics" | sed -n 's/^sea_records_total{result="dropped"} //p')
  preempted=$(echo "$metrics" | sed -n 's/^sea_preempted_batches_total{.*} //p')
  kill -TERM $pid; wait $pid || true
  mb=$(du -sm "$REC" | cut -f1)
  # label,image,fps,frames,errors,p50,p99 -> the CSV row
  IFS=, read -r _ _ fps frames errs p50 p99 <<< "$s"
  echo "$round,$name,$fps,$frames,$errs,$p50,$p99,$rps,$ferr,$written,$dropped,$mb,$preempted" | tee -a "$CSV"
}
for round in $(seq "$ROUNDS"); do
  run_case "$round" alone none
  run_case "$round" levels 2
  run_case "$round" levels-nopreempt 2 --preempt false
  run_case "$round" lower-instance 2 --lower-priority-instance true
  run_case "$round" lower-instance-nice19 2 --lower-priority-instance true --lower-priority-nice 19
  run_case "$round" levels-nice0 2 --lower-priority-nice 0
  run_case "$round" one-level 0 --priority-levels 1
  run_case "$round" bulk-b1 2 --queue-policy 2:max_batch_size=1
  run_case "$round" bulk-b2 2 --queue-policy 2:max_batch_size=2
  run_case "$round" bulk-b1-nice19 2 --queue-policy 2:max_batch_size=1 --lower-priority-nice 19
  run_case "$round" bulk-b1-nice0 2 --queue-policy 2:max_batch_size=1 --lower-priority-nice 0
  run_case "$round" bulk-b1-nice19-nopreempt 2 --queue-policy 2:max_batch_size=1 --lower-priority-nice 19 --preempt false
  run_case "$round" flood-only 2
  run_case "$round" flood-only-nice0 2 --lower-priority-nice 0
  run_case "$round" flood-only-lower-instance 2 --lower-priority-instance true
  run_case "$round" alone-nospin none --ort-spinning false
  run_case "$round" levels-nospin 2 --ort-spinning false
  run_case "$round" levels-nospin-nopreempt 2 --ort-spinning false --preempt false
  run_case "$round" levels-nice0-nospin 2 --ort-spinning false --lower-priority-nice 0
  run_case "$round" bulk-b1-nice19-nospin 2 --ort-spinning false --queue-policy 2:max_batch_size=1 --lower-priority-nice 19
  run_case "$round" levels-b1 2 --max-batch-size 1 --queue-policy 2:max_queue_size=1,when_full=wait
  run_case "$round" alone+rec none --record "$REC"
  run_case "$round" levels+rec 2 --record "$REC"
done
$PY - "$CSV" <<'PYEOF'
import csv, sys, statistics as st, collections
rows = list(csv.DictReader(open(sys.argv[1])))
by = collections.defaultdict(list)
for r in rows:
    by[r["case"]].append(r)
def med(rs, k):
    v = [float(r[k]) for r in rs if r[k] not in ("", None)]
    return st.median(v) if v else float("nan")
base = med(by["alone"], "stream_p99_ms")
print("| case | stream p50 ms | stream p99 ms | p99 / alone | stream errors | flood images/s | records written / dropped | batches stopped |")
print("|---|---|---|---|---|---|---|---|")
for case, rs in by.items():
    p99 = med(rs, "stream_p99_ms")
    recs = " / ".join(str(sum(int(float(r[k] or 0)) for r in rs)) for k in ("records_written", "records_dropped"))
    print(f"| {case} | {med(rs, 'stream_p50_ms'):.1f} | {p99:.1f} | {p99 / base:.2f} | "
          f"{sum(int(r['stream_errors'] or 0) for r in rs)} | {med(rs, 'flood_rps'):.1f} | {recs} | "
          f"{sum(int(float(r.get('preempted_batches') or 0)) for r in rs)} |")
PYEOF
