#!/usr/bin/env bash
# Fetches ONNX Runtime's shared library from the pinned PyPI wheel, checks the wheel's
# sha256 and keeps the library in .ort/ (the first place sea-serve looks after
# --ort-lib / SEA_ORT_LIB). Idempotent.
#   scripts/setup-ort.sh         # CPU build (onnxruntime) into .ort/
#   scripts/setup-ort.sh --gpu   # CUDA 13 build (onnxruntime-gpu, ~256 MB wheel) into .ort-gpu/,
#                                # with its CUDA and TensorRT providers; run with
#                                # --ort-lib .ort-gpu/libonnxruntime.so --device cuda
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=1.31.1
if [[ "${1:-}" == --gpu ]]; then
  PACKAGE=onnxruntime-gpu
  WHEEL=onnxruntime_gpu-$VERSION-cp311-cp311-manylinux_2_28_x86_64.whl
  SHA256=e26c475fe361b2015f45b4b824bd13f0bb20204e59b62814e6f0acd5f3d491a6
  DEST=${SEA_ORT_GPU_DIR:-.ort-gpu}
  EXTRA="libonnxruntime_providers_cuda.so libonnxruntime_providers_tensorrt.so"
else
  PACKAGE=onnxruntime
  WHEEL=onnxruntime-$VERSION-cp311-cp311-manylinux_2_28_x86_64.whl
  SHA256=5752bd508126ae7c49894d3b9d2e83f0c3d487319246d04c444b393308d7ad7f
  DEST=${SEA_ORT_DIR:-.ort}
  EXTRA=""
fi
LIB=libonnxruntime.so.$VERSION
if [[ -f "$DEST/$LIB" ]]; then
  exit 0
fi
case "$(uname -m)" in
  x86_64) ;;
  *) echo "setup-ort: only x86_64 Linux is pinned here; set SEA_ORT_LIB to your own $LIB" >&2; exit 1 ;;
esac
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download --disable-pip-version-check -q --no-deps --only-binary=:all: \
  --python-version 3.11 --platform manylinux_2_28_x86_64 \
  -d "$tmp" "$PACKAGE==$VERSION"
echo "$SHA256  $tmp/$WHEEL" | sha256sum -c --quiet - || {
  echo "setup-ort: checksum mismatch for $WHEEL" >&2; exit 1; }
mkdir -p "$DEST"
python3 - "$tmp/$WHEEL" "$DEST" "$LIB" libonnxruntime_providers_shared.so $EXTRA <<'PY'
import sys, zipfile, pathlib
wheel, dest, *names = sys.argv[1:]
with zipfile.ZipFile(wheel) as z:
    for name in names:
        data = z.read(f"onnxruntime/capi/{name}")
        (pathlib.Path(dest) / name).write_bytes(data)
PY
ln -sf "$LIB" "$DEST/libonnxruntime.so"
echo "setup-ort: $DEST/$LIB ready" >&2
