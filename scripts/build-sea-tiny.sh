#!/usr/bin/env bash
# Reproduces models/sea-tiny: synthetic data, training (tiny config, Seen split), evaluation
# on Seen and Unseen test splits (Unseen with its own model trained on the Unseen train split),
# export with golden outputs and the int8 variant. Deterministic for a given seed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=../.venv/bin/python
cd models
DATA=data/synth-agd20k
[[ -d $DATA ]] || $PY -m sea.synth --out $DATA
$PY -m sea.train --config tiny --data $DATA --out build/sea-tiny
$PY -m sea.export --checkpoint build/sea-tiny/checkpoint.pt --out build/sea-tiny/bundle --golden-data $DATA --int8
$PY -m sea.eval --bundle build/sea-tiny/bundle --data $DATA --split Seen --json build/sea-tiny/eval-seen.json
$PY -m sea.eval --bundle build/sea-tiny/bundle --data $DATA --split Seen --vision vision.int8.onnx --json build/sea-tiny/eval-seen-int8.json
if [[ "${SEA_SKIP_UNSEEN:-0}" != 1 ]]; then
  $PY -m sea.train --config tiny --data $DATA --split Unseen --out build/sea-tiny-unseen
  $PY -m sea.export --checkpoint build/sea-tiny-unseen/checkpoint.pt --out build/sea-tiny-unseen/bundle
  $PY -m sea.eval --bundle build/sea-tiny-unseen/bundle --data $DATA --split Unseen --json build/sea-tiny/eval-unseen.json
fi
metrics=(build/sea-tiny/eval-seen.json)
[[ -f build/sea-tiny/eval-unseen.json ]] && metrics+=(build/sea-tiny/eval-unseen.json)
rm -rf sea-tiny
$PY -m sea.export --checkpoint build/sea-tiny/checkpoint.pt --out sea-tiny --golden-data $DATA --int8 --metrics "${metrics[@]}"
du -sh sea-tiny
