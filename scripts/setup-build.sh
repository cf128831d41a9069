#!/usr/bin/env bash
# Installs what building the server needs beyond Rust and a C compiler: cmake and nasm, with
# which the `turbojpeg` crate builds libjpeg-turbo (SIMD, scaled decoding; see src/imaging/)
# from the source it vendors. Debian/Ubuntu (apt); elsewhere install both by hand.
# Idempotent: does nothing when both are on PATH.
set -euo pipefail
if command -v cmake >/dev/null && command -v nasm >/dev/null; then
  exit 0
fi
if ! command -v apt-get >/dev/null; then
  echo "setup-build: cmake and nasm are needed to build libjpeg-turbo; install them (no apt-get here)" >&2
  exit 1
fi
echo "setup-build: installing cmake and nasm (apt)" >&2
SUDO=""
[[ $(id -u) == 0 ]] || SUDO=sudo
$SUDO apt-get update -q
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends cmake nasm
