#!/usr/bin/env bash
# Builds what the container image ships into DIST (default dist/): the sea-serve binary,
# ONNX Runtime's shared library beside it (lib/, where sea-serve looks next to its
# executable) and the default bundle (models/sea-tiny). The Dockerfile runs this with
# PROFILE=release; `make test` runs it with PROFILE=dev (reusing the test build) and then
# scripts/smoke-dist.sh, so every step of the image build is exercised without Docker.
set -euo pipefail
cd "$(dirname "$0")/.."
PROFILE=${PROFILE:-release}
DIST=${DIST:-dist}
./scripts/setup-build.sh
./scripts/setup-ort.sh
# The image builds the binary alone. `make test` passes the test build's targets
# (DIST_TARGETS="--workspace --bins --tests"): the same feature set, so nothing is rebuilt.
read -ra targets <<< "${DIST_TARGETS:---bin sea-serve}"
cargo build --locked --profile "$PROFILE" "${targets[@]}"
out=target/$([[ $PROFILE == dev ]] && echo debug || echo "$PROFILE")
rm -rf "$DIST"
mkdir -p "$DIST/lib" "$DIST/models"
cp "$out/sea-serve" "$DIST/"
cp -P .ort/libonnxruntime.so* .ort/libonnxruntime_providers_shared.so "$DIST/lib/"
cp -r models/sea-tiny "$DIST/models/"
echo "build-dist: $DIST ($(du -sh "$DIST" | cut -f1)) from the $PROFILE profile" >&2
