#!/usr/bin/env bash
# Creates the model toolchain's Python venv in .venv (idempotent: a stamp records the
# requirement files it was built from, so a changed pin rebuilds it).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${SEA_VENV:-.venv}
PY=${PYTHON:-python3}
stamp="$VENV/.sea-stamp"
want=$(cat models/requirements-torch.txt models/requirements.txt models/requirements-nodeps.txt models/constraints.txt models/pyproject.toml | sha256sum | cut -d' ' -f1)
if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
  exit 0
fi
pip() { "$VENV/bin/python" -m pip --disable-pip-version-check -q "$@"; }
torch_pin=$(cut -d= -f3 models/constraints.txt)
have=$("$VENV/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)
if [[ "$have" != "$torch_pin" ]]; then
  echo "setup-venv: building $VENV (PyTorch is large: a few minutes on first run)" >&2
  rm -rf "$VENV"
  "$PY" -m venv "$VENV"
  pip install -r models/requirements-torch.txt
else
  echo "setup-venv: updating $VENV (torch $have kept)" >&2
fi
pip install -c models/constraints.txt -r models/requirements.txt
pip install --no-deps -c models/constraints.txt -r models/requirements-nodeps.txt
pip install --no-deps -e models
# Refuse a venv whose torch moved off the pin.
"$VENV/bin/python" - <<'PY'
import torch, sys
want = open("models/constraints.txt").read().split("==")[1].strip()
if not torch.__version__.startswith(want):
    sys.exit(f"setup-venv: torch {torch.__version__} installed, {want} pinned")
PY
echo "$want" > "$stamp"
