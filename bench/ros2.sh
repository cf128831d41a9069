#!/usr/bin/env bash
# ROS 2 transport latency (docs/benchmarks.md, "ROS 2"): a 30 fps camera of a real photograph
# (bench/photos.sh) through the Zenoh transport and, in the same run, through gRPC
# PredictStream, sea-tiny at default options, perf build, 150 frames each:
#   640x480   as an rgb8 sensor_msgs/Image      vs  PredictStream raw RGB8 frames
#   1920x1080 as a CompressedImage (its JPEG)   vs  PredictStream JPEG frames
# p50 / p99 ms from the frame leaving the camera to its answer, frames without an OK answer,
# server CPU per frame (gRPC: over the whole stream, its 10 warm-up frames included) and
# (ROS 2) the mean engine (queue + preprocess + inference) and postprocess times it reports.
# Two more ROS 2 rows per photograph: --ros-heatmap off (what the heatmap image costs) and
# --ros-heatmap png (the heatmap as image_transport's compressed PNG, the bytes gRPC sends).
# CSV to OUT (docs/benchmarks/ros2.csv); table to stdout.
#   bench/ros2.sh [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/benchmarks/ros2.csv}
./scripts/setup-ort.sh
./scripts/setup-test-venv.sh
PY=$PWD/.venv-test/bin/python
cargo build --profile perf -p sea-serve --bins
BIN=target/perf/sea-serve
PHOTOS=$(./bench/photos.sh)
. scripts/sea-ready.sh
# utime + stime of a process, in clock ticks.
cpu_ticks() { awk '{print $14 + $15}' "/proc/$1/stat"; }
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
SERVE="$BIN serve --model models/sea-tiny --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 --intra-threads $(nproc)"
echo "label,image,transport,fps,frames,not_ok,p50_ms,p99_ms,server_cpu_ms_per_frame,engine_ms,postprocess_ms" > "$OUT"
for run in 1 2; do
  for case in "cups-640x480|--raw|--raw|grpc-rgb8" "autumn-1920x1080|--compressed||grpc-jpeg"; do
    IFS='|' read -r name ros grpc_flag grpc_label <<< "$case"
    photo=$PHOTOS/$name.jpg
    $PY bench/ros2.py "$photo" "$ros" --serve "$SERVE" --label "run $run" >> "$OUT"
    $PY bench/ros2.py "$photo" "$ros" --serve "$SERVE --ros-heatmap off" --label "run $run heatmap off" >> "$OUT"
    $PY bench/ros2.py "$photo" "$ros" --serve "$SERVE --ros-heatmap png" --label "run $run heatmap png" >> "$OUT"
    SEA_LOG_FORMAT=json $SERVE 2> "$LOG" &
    pid=$!
    sea_ready $pid "$LOG"
    cpu0=$(cpu_ticks $pid)
    line=$($PY bench/stream.py "$grpc" "$photo" --frames 150 --fps 30 $grpc_flag --label "run $run")
    # Server CPU over the whole stream (its 10 warm-up frames included) per frame.
    cpu=$(( $(cpu_ticks $pid) - cpu0 ))
    echo "$line" | awk -F, -v k="$grpc_label" -v c="$cpu" -v hz="$(getconf CLK_TCK)" \
      '{printf "%s,%s,%s,%s,%s,%s,%s,%s,%.2f,,\n", $1, $2, k, $3, $4, $5, $6, $7, c * 1000 / hz / 160}' >> "$OUT"
    kill -TERM $pid
    wait $pid || true
  done
done
column -s, -t < "$OUT"
