#!/usr/bin/env bash
# Runs DIST (from build-dist.sh) the way the container does: from another directory, every
# setting through SEA_* variables, no .ort/ in sight. Checks readiness (the HEALTHCHECK's
# URL), one prediction over HTTP, then SIGTERM → exit 0.
set -euo pipefail
cd "$(dirname "$0")/.."
DIST=$(realpath "${DIST:-dist}")
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
grpc=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
img=$(realpath models/sea-tiny/golden/case0.jpg)
cd /
# The Dockerfile's ENV, with DIST for /app.
SEA_ORT_LIB="$DIST/lib/libonnxruntime.so.1.31.1" SEA_MODEL="$DIST/models/sea-tiny" SEA_HTTP_ADDR="127.0.0.1:$port" SEA_GRPC_ADDR="127.0.0.1:$grpc" \
  SEA_LOG_FORMAT=json "$DIST/sea-serve" serve 2>/tmp/sea-smoke-dist.log &
pid=$!
trap 'kill -9 $pid 2>/dev/null || true' EXIT
for _ in $(seq 300); do
  curl -fsS "http://127.0.0.1:$port/readyz" >/dev/null 2>&1 && break
  sleep 0.1
done
curl -fsS "http://127.0.0.1:$port/readyz"
caption=$(curl -fsS -H 'content-type: image/jpeg' --data-binary "@$img" "http://127.0.0.1:$port/v1/affordance?top_k=1&heatmap=none" \
  | python3 -c 'import json, sys; print(json.load(sys.stdin)["predictions"][0]["caption"])')
kill -TERM $pid
wait $pid
echo "smoke-dist: ready, predicted \"$caption\", exited 0 on SIGTERM" >&2
