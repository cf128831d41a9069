#!/usr/bin/env bash
# GPU-only checks (`make test-gpu`, not part of `make test`): fails, never skips, when this
# machine has no NVIDIA GPU. With one: the server on --device cuda and tensorrt reports the
# device and gives the golden image the same captions as on the CPU.
# Needs the CUDA 13 runtime, cuBLAS, cuFFT and cuDNN 9 findable (system CUDA, or NVIDIA's
# CUDA 13 wheels' lib folders in LD_LIBRARY_PATH).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v nvidia-smi >/dev/null || ! nvidia-smi -L; then
  echo "test-gpu: no NVIDIA GPU here (nvidia-smi finds none): GPU checks cannot run" >&2
  exit 1
fi
./scripts/setup-ort.sh
./scripts/setup-ort.sh --gpu
cargo build --release --bin sea-serve
BIN=target/release/sea-serve
IMG=models/sea-tiny/golden/case0.jpg
captions() { "$BIN" predict "$@" "$IMG" | grep -E '^ +[0-9]\.' | cut -c1-40; }
want=$(captions --device cpu)
for device in cuda tensorrt; do
  got=$(captions --device "$device" --ort-lib .ort-gpu/libonnxruntime.so)
  if [[ "$got" != "$want" ]]; then
    printf 'test-gpu: %s captions differ from the CPU:\n%s\nvs\n%s\n' "$device" "$got" "$want" >&2
    exit 1
  fi
  echo "test-gpu: $device gives the CPU's captions" >&2
done
"$BIN" serve --device cuda --ort-lib .ort-gpu/libonnxruntime.so --http-addr 127.0.0.1:18180 --grpc-addr 127.0.0.1:18181 &
pid=$!
trap 'kill $pid 2>/dev/null || true' EXIT
for _ in $(seq 300); do curl -sf http://127.0.0.1:18180/readyz >/dev/null && break; sleep 0.2; done
curl -sf http://127.0.0.1:18180/v1/model | python3 -c 'import json,sys; d=json.load(sys.stdin)["device"]; assert d == "cuda:0", d; print("test-gpu: /v1/model device", d)'
