#!/usr/bin/env bash
# Runs DIST (from build-dist.sh) the way the container does: from another directory, every
# setting through SEA_* variables, no .ort/ in sight. Checks readiness (the HEALTHCHECK's
# URL), one prediction over HTTP, then SIGTERM → exit 0.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/sea-ready.sh
DIST=$(realpath "${DIST:-dist}")
img=$(realpath models/sea-tiny/golden/case0.jpg)
log=$(mktemp --suffix .sea-smoke-dist.log)
cd /
# The Dockerfile's ENV, with DIST for /app and ports the server picks itself.
SEA_ORT_LIB="$DIST/lib/libonnxruntime.so.1.31.1" SEA_MODEL="$DIST/models/sea-tiny" SEA_HTTP_ADDR=127.0.0.1:0 SEA_GRPC_ADDR=127.0.0.1:0 \
  SEA_LOG_FORMAT=json "$DIST/sea-serve" serve 2>"$log" &
pid=$!
trap 'kill -9 $pid 2>/dev/null || true; rm -f "$log"' EXIT
sea_ready $pid "$log"
caption=$(curl -fsS --max-time 30 -H 'content-type: image/jpeg' --data-binary "@$img" "http://$http/v1/affordance?top_k=1&heatmap=none" \
  | python3 -c 'import json, sys; print(json.load(sys.stdin)["predictions"][0]["caption"])') || sea_fail "$log" "smoke-dist: no prediction"
kill -TERM $pid
wait $pid || sea_fail "$log" "smoke-dist: exit status $? on SIGTERM"
echo "smoke-dist: ready, predicted \"$caption\", exited 0 on SIGTERM" >&2
