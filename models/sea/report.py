"""The Markdown tables of models/README.md, from `sea.eval --json` results.

    python -m sea.report --model "sea-tiny 0.3.0=build/sea-tiny/eval.json" --model "dense=build/sea-tiny-dense/eval.json" ...

One table per split given: the baselines (uniform, centre, object-mask and part-mask oracles,
from the first result of that split), then each model's top-1 map and, where present, its
ground-truth-pair (Seen) or ground-truth-action (Unseen) map, part discrimination and the
caption accuracies; `--per-action NAME` adds the per-action table of one model, with its wins
over the centre prior.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _f(v, pct=False):
    return "" if v is None else f"{100 * v:.1f}" if pct else f"{v:.3f}"


def _map_cells(o, p):
    return [_f(o.get(f"{p}_KLD")), _f(o.get(f"{p}_SIM")), _f(o.get(f"{p}_NSS"))]


def split_table(results: list[tuple[str, dict]]) -> str:
    """Baselines and models of one split (all `results` share it)."""
    head = "| map | KLD ↓ | SIM ↑ | NSS ↑ | part discr. | T_a@1 | T_a@5 | T_o@1 | T_o@5 |"
    lines = [head, "|---" * 9 + "|"]
    o = results[0][1]["overall"]
    for name, p in (("uniform", "uniform"), ("centre Gaussian", "centre"),
                    ("object mask (oracle)", "object_mask"), ("part mask (oracle)", "part_mask")):
        if o.get(f"{p}_KLD") is not None:
            lines.append(f"| {name} | " + " | ".join(_map_cells(o, p)) + " | | | | | |")
    for name, res in results:
        o = res["overall"]
        caps = [_f(o.get(k), pct=True) for k in ("T_a@1", "T_a@5", "T_o@1", "T_o@5")]
        lines.append(f"| **{name}**, top-1 | " + " | ".join(_map_cells(o, "top1")) +
                     f" | {_f(o.get('part_discrimination'), pct=True)} | " + " | ".join(caps) + " |")
        for label, p in (("GT pair", "gt"), ("GT action", "action")):
            if o.get(f"{p}_KLD") is not None and (p == "gt" or o.get("gt_KLD") is None):
                lines.append(f"| {name}, {label} | " + " | ".join(_map_cells(o, p)) + " | | | | | |")
    return "\n".join(lines)


def per_action_table(res: dict) -> str:
    """Per action: the top-1 map against the centre prior on all three metrics."""
    lines = ["| action | images | top-1 KLD ↓ | centre KLD | top-1 SIM ↑ | centre SIM | top-1 NSS ↑ | centre NSS | beats centre on all three |",
             "|---" * 9 + "|"]
    wins = 0
    for a, r in res["per_action"].items():
        win = r["top1_KLD"] < r["centre_KLD"] and r["top1_SIM"] > r["centre_SIM"] and r["top1_NSS"] > r["centre_NSS"]
        wins += win
        lines.append(f"| {a} | {r['images']} | {r['top1_KLD']:.2f} | {r['centre_KLD']:.2f} | {r['top1_SIM']:.3f} | "
                     f"{r['centre_SIM']:.3f} | {r['top1_NSS']:.2f} | {r['centre_NSS']:.2f} | {'yes' if win else 'no'} |")
    lines.append(f"\n{wins} of {len(res['per_action'])} actions beat the centre prior on all three metrics.")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", action="append", required=True, metavar="NAME=EVAL_JSON")
    p.add_argument("--per-action", metavar="NAME", help="also the per-action table of this model")
    a = p.parse_args(argv)
    results = []
    for item in a.model:
        name, _, path = item.partition("=")
        results.append((name, json.loads(Path(path).read_text())))
    for split in dict.fromkeys(r["split"] for _, r in results):
        group = [(n, r) for n, r in results if r["split"] == split]
        print(f"### {split} ({group[0][1]['images']} test images)\n\n{split_table(group)}\n")
    if a.per_action:
        print(per_action_table(dict(results)[a.per_action]))


if __name__ == "__main__":
    main()
