#!/usr/bin/env bash
# Installs the browser the UI tests drive (tests/python/test_ui.py): Debian's chromium and
# chromium-driver, from the distribution (their own download sites are not reachable here).
# Idempotent: does nothing when both are on PATH.
set -euo pipefail
if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then
  exit 0
fi
echo "setup-browser: installing chromium and chromium-driver (apt)" >&2
SUDO=""
[[ $(id -u) == 0 ]] || SUDO=sudo
$SUDO apt-get update -q
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends chromium chromium-driver
