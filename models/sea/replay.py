"""Checks that the committed code reproduces a training run: replays its first steps and
compares every loss term with the run's `train_log.json`, bit for bit.

    python -m sea.replay --run build/sea-tiny --data data/synth-agd20k --steps 30 [--set KEY=VALUE ...]

The config is the checkpoint's own (so the schedule, thread count and seed are the run's);
`--set` must repeat any override the run was trained with. Exits non-zero on the first
difference. A full rebuild (`make model`) is the complete check; this one takes minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from . import train as tr
from .config import load_config


class _Enough(Exception):
    pass


def replay(run: Path, data: Path, steps: int, overrides: dict, split: str) -> list[dict]:
    """The first `steps` records of a fresh training with the run's config, as `train` logs them."""
    ck = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    cfg = load_config(ck["config"]["name"].removeprefix("sea-"), {"train.split": split, **overrides})
    records = []
    inner = {"locate": tr.locate_losses, "paper": tr.paper_losses}[cfg.loss.recipe]

    def recording(*args, **kwargs):
        if len(records) == steps:
            raise _Enough
        parts, stats = inner(*args, **kwargs)
        records.append({k: float(v.detach()) for k, v in parts.items()} | stats)
        return parts, stats

    name = {"locate": "locate_losses", "paper": "paper_losses"}[cfg.loss.recipe]
    setattr(tr, name, recording)
    try:
        tr.train(cfg, data, Path("/nonexistent-replay-output"), log=lambda s: None)
    except _Enough:
        pass
    finally:
        setattr(tr, name, inner)
    return records


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a training output folder (checkpoint.pt, train_log.json)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    ck = torch.load(a.run / "checkpoint.pt", map_location="cpu", weights_only=False)
    logged = json.loads((a.run / "train_log.json").read_text())[:a.steps]
    got = replay(a.run, a.data, a.steps, tr.overrides(tr.parser().parse_args(
        ["--data", ".", "--out", "."] + [x for s in a.set for x in ("--set", s)])), ck["split"])
    for i, (want, have) in enumerate(zip(logged, got), 1):
        for k, v in have.items():
            if want[k] != v:
                sys.exit(f"step {i}: {k} {v!r} != logged {want[k]!r}")
    print(f"the first {len(got)} steps match {a.run}/train_log.json bit for bit ({len(got[0])} terms each)")


if __name__ == "__main__":
    main()
