#!/usr/bin/env bash
# Reproduces models/sea-tiny (v0.6): synthetic data; per split, masked image modelling of the
# tiny encoders on the split's training images (sea.pretrain, no labels); then four trainings
# of the tiny config — the shipped model (weak supervision, LOCATE's recipe, Seen split,
# fine-tuned from its split's pretrained encoders), its Unseen-split twin (the same on the
# Unseen split; both 12 epochs, the config's), and the labelled dense-supervision variant
# (0.2.0's recipe plus L_map = 1, 5 epochs, from scratch) on both splits for comparison —
# each evaluated on its split's test set; the shipped bundle (golden outputs, samples, int8
# and float16 variants, its own and its twin's figures in its provenance) is exported as soon
# as its two trainings are done.
# Two jobs at a time, one thread each. Deterministic for a given seed, thread count, data
# and code (models/README.md says how that was checked).
set -euo pipefail
cd "$(dirname "$0")/../models"
PY=../.venv/bin/python
DATA=data/synth-agd20k
B=build
if ! grep -qs 'synth-agd20k/3' $DATA/README.txt; then
  rm -rf $DATA
  $PY -m sea.synth --out $DATA
fi
DENSE=(--set loss.recipe=paper --set train.exo_per_ego=1 --set train.epochs=5 --set loss.weights.cos=0.5 --set loss.weights.map=1.0)
run() {  # run NAME SPLIT [train args...]: train, export (with int8), evaluate on SPLIT's test set
  local name=$1 split=$2; shift 2
  $PY -m sea.train --config tiny --data $DATA --split "$split" --out $B/$name "$@" &&
    $PY -m sea.export --checkpoint $B/$name/checkpoint.pt --out $B/$name/bundle --int8 &&
    $PY -m sea.eval --bundle $B/$name/bundle --data $DATA --split "$split" --json $B/$name/eval.json
}
# Two trainings at a time, one thread each (the tiny config's `train.threads: 1`). Each
# job's output is in $B/<name>.log. First the bundle: the shipped model and its Unseen twin
# (whose figures its provenance carries); then, for comparison in models/README.md only, the
# dense variant on both splits.
mkdir -p $B
job() {  # job NAME SPLIT [train args...]: `run` in the background, its output in $B/NAME.log
  run "$@" > "$B/$1.log" 2>&1 &
}
finish() {  # finish PID NAME: wait for a job; on failure show its log and stop
  wait "$1" || { tail -n 40 "$B/$2.log"; echo "build-sea-tiny: $2 failed (log: models/$B/$2.log)" >&2; exit 1; }
}
pretrained() {  # pretrained NAME SPLIT [train args...]: sea.pretrain for SPLIT, then `run` from it
  local name=$1 split=$2; shift 2
  $PY -m sea.pretrain --config tiny --data $DATA --split "$split" --out $B/$name-mim &&
    run "$name" "$split" --set pretrained.backbones=$B/$name-mim/backbones.pt "$@"
}
pretrained sea-tiny Seen > $B/sea-tiny.log 2>&1 & shipped=$!
pretrained sea-tiny-unseen Unseen > $B/sea-tiny-unseen.log 2>&1 & twin=$!
# The twin finishes first: its core starts the dense variant on Seen meanwhile.
finish $twin sea-tiny-unseen
if [[ "${SEA_SKIP_VARIANTS:-0}" != 1 ]]; then
  job sea-tiny-dense Seen "${DENSE[@]}"; dense=$!
fi
finish $shipped sea-tiny
$PY -m sea.eval --bundle $B/sea-tiny/bundle --data $DATA --split Seen --vision vision.int8.onnx \
  --json $B/sea-tiny/eval-int8.json
rm -rf sea-tiny
$PY -m sea.export --checkpoint $B/sea-tiny/checkpoint.pt --out sea-tiny --golden-data $DATA --int8 --fp16 --version 0.6.0 \
  --metrics "sea-tiny 0.6.0 (this bundle; weak supervision, pretrained by masked image modelling)=$B/sea-tiny/eval.json" \
            "sea-tiny 0.6.0 (this bundle), int8 vision=$B/sea-tiny/eval-int8.json" \
            "sea-tiny-unseen (NOT this bundle: same recipe trained on the Unseen train split)=$B/sea-tiny-unseen/eval.json"
if [[ "${SEA_SKIP_VARIANTS:-0}" != 1 ]]; then
  job sea-tiny-dense-unseen Unseen "${DENSE[@]}"; dense_unseen=$!
  finish $dense sea-tiny-dense
  finish $dense_unseen sea-tiny-dense-unseen
fi
du -sh sea-tiny
