"""Evaluates a bundle on an AGD20K-layout test split, through ONNX Runtime (what the server runs).

    python -m sea.eval --bundle models/sea-tiny --data models/data/synth-agd20k --split Seen [--json out.json]

Reports KLD / SIM / NSS of the map of the model's own top-1 (action, object) prediction
(SEA's protocol), of the ground-truth pair's map when the model knows the pair, of the map of
the best-ranked pair with the ground-truth action (LOCATE's protocol: the action is given;
on Unseen the only one, as the test objects are not in the vocabulary), T_a@1/5 and T_o@1/5
(rankings of the action and object heads), and baselines that tell chance from localisation:
a uniform map, the centre Gaussian, and (where the split has them) the object-mask and
part-mask oracles. Part discrimination (where the split has `parts.json`): on images of
objects with actions on different parts, how often the map of the ground-truth action scores
a lower KLD against the GT than the map of another of the object's actions on another part
(chance 0.5). Maps are compared before the β threshold (continuous maps, as the field scores
them).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from . import metrics, predict
from .bundle import Bundle
from .dataset import load_gt, load_image, load_split, normalise


def evaluate(bundle: Bundle, data: Path, split: str, batch: int = 32, limit: int | None = None,
             subset: str = "testset", beta: float | None = None) -> dict:
    """Scores `bundle` on `split`'s `subset`; with `beta`, the maps are thresholded at β first
    (F_β as served: values below β set to 0) — for the β sweep; otherwise scored before β."""
    sp = load_split(data, split, subset)
    test = [s for s in sp.test if s.gt is not None][:limit]
    if not test:
        raise SystemExit(f"{data}/{split}/testset: no images with GT heatmaps")
    m = bundle.manifest
    size = (m["preprocess"]["height"], m["preprocess"]["width"])
    actions = [a["label"] for a in m["actions"]]
    objects = [o["label"] for o in m["objects"]]
    centre = metrics.centre_gaussian()
    by_action: dict[str, list[int]] = defaultdict(list)
    for i, (a, _) in enumerate(bundle.pairs):
        by_action[a].append(i)

    def score_map(patches_i, pair, gt):
        m = metrics.to_eval_map(predict.cosine_grid(patches_i, bundle.text_embeds[pair], bundle.grid, np.float64))
        if beta is not None:
            m = np.where(m >= beta, m, 0.0)
        return metrics.heatmap_metrics(m, gt)

    uniform = metrics.uniform()
    rows = []
    for start in range(0, len(test), batch):
        chunk = test[start:start + batch]
        x = normalise(np.stack([load_image(s.path, size[0]) for s in chunk]), m["preprocess"]["mean"], m["preprocess"]["std"])
        la, lo, patches = bundle.run_vision(x)
        for i, s in enumerate(chunk):
            scores = predict.pair_scores(la[i], lo[i], bundle.pair_index)
            best = predict.top_k(scores, 1)[0]
            gt = load_gt(s.gt, metrics.SIZE)

            def pair_of(action):
                """The map a robot gets for `action` on this object: the pair if known, else the
                best-ranked pair with the action (None when no pair has it)."""
                if (action, s.obj) in bundle.pair_lookup:
                    return bundle.pair_lookup[(action, s.obj)]
                return max(by_action[action], key=lambda j: (scores[j], -j)) if by_action.get(action) else None

            row = {"image": str(s.path), "action": s.action, "object": s.obj,
                   "pred_action": bundle.pairs[best][0], "pred_object": bundle.pairs[best][1],
                   **{f"top1_{k}": v for k, v in score_map(patches[i], best, gt).items()},
                   **{f"uniform_{k}": v for k, v in metrics.heatmap_metrics(uniform, gt).items()},
                   **{f"centre_{k}": v for k, v in metrics.heatmap_metrics(centre, gt).items()}}
            for kind, path in sorted(s.masks.items()):
                row.update({f"{kind}_mask_{k}": v for k, v in metrics.heatmap_metrics(load_gt(path, metrics.SIZE), gt).items()})
            if (s.action, s.obj) in bundle.pair_lookup:
                row.update({f"gt_{k}": v for k, v in score_map(patches[i], bundle.pair_lookup[(s.action, s.obj)], gt).items()})
            if by_action.get(s.action):
                act = max(by_action[s.action], key=lambda j: (scores[j], -j))
                row.update({f"action_{k}": v for k, v in score_map(patches[i], act, gt).items()})
            rivals = [a for (a, o), part in sp.parts.items()
                      if o == s.obj and a != s.action and part != sp.parts.get((s.action, s.obj))]
            own = pair_of(s.action)
            if rivals and own is not None:
                kld_own = score_map(patches[i], own, gt)["KLD"]
                wins = [metrics.win(kld_own, score_map(patches[i], j, gt)["KLD"])
                        for j in (pair_of(a) for a in rivals) if j is not None]
                if wins:
                    row["part_discrimination"] = float(np.mean(wins))
            ra = [actions[j] for j in np.argsort(-la[i], kind="stable")]
            ro = [objects[j] for j in np.argsort(-lo[i], kind="stable")]
            for k in (1, 5):
                row[f"T_a@{k}"] = metrics.topk_hit(ra, s.action, k)
                row[f"T_o@{k}"] = metrics.topk_hit(ro, s.obj, k)
            rows.append(row)
    return {**summarise(rows, split, str(data)), "subset": subset, "beta": beta}


def _mean(rows, key):
    vals = [r[key] for r in rows if key in r]
    return float(np.mean(vals)) if vals else None


MAPS = ["top1", "gt", "action", "uniform", "centre", "object_mask", "part_mask"]
KEYS = [f"{m}_{k}" for m in MAPS for k in ("KLD", "SIM", "NSS")] + ["part_discrimination", "T_a@1", "T_a@5", "T_o@1", "T_o@5"]


def summarise(rows: list[dict], split: str, data: str) -> dict:
    per_action = defaultdict(list)
    for r in rows:
        per_action[r["action"]].append(r)
    return {"split": split, "data": data, "images": len(rows),
            "overall": {k: _mean(rows, k) for k in KEYS},
            "per_action": {a: {"images": len(rs), **{k: _mean(rs, k) for k in KEYS}} for a, rs in sorted(per_action.items())},
            "rows": rows}


def format_table(res: dict) -> str:
    o = res["overall"]
    lines = [f"{res['split']}: {res['images']} images ({res['data']})",
             f"{'map':<22}{'KLD↓':>8}{'SIM↑':>8}{'NSS↑':>8}"]
    for name, p in (("top-1 prediction", "top1"), ("ground-truth pair", "gt"), ("best pair of GT action", "action"),
                    ("uniform", "uniform"), ("centre Gaussian", "centre"), ("object mask (oracle)", "object_mask"),
                    ("part mask (oracle)", "part_mask")):
        if o[f"{p}_KLD"] is not None:
            lines.append(f"{name:<22}{o[p + '_KLD']:>8.3f}{o[p + '_SIM']:>8.3f}{o[p + '_NSS']:>8.3f}")
    if o["part_discrimination"] is not None:
        lines.append(f"part discrimination {100 * o['part_discrimination']:.1f} % (chance 50 %)")
    lines.append(f"T_a@1 {100 * o['T_a@1']:.1f}  T_a@5 {100 * o['T_a@5']:.1f}  T_o@1 {100 * o['T_o@1']:.1f}  T_o@5 {100 * o['T_o@5']:.1f}")
    return "\n".join(lines)


def per_action_table(res: dict) -> str:
    """A Markdown table per action: images, caption accuracies, top-1 map and centre KLD."""
    lines = ["| action | images | T_a@1 | T_a@5 | T_o@1 | top-1 KLD ↓ | top-1 NSS ↑ | centre KLD |", "|---|---|---|---|---|---|---|---|"]
    for a, r in res["per_action"].items():
        lines.append(f"| {a} | {r['images']} | {100 * r['T_a@1']:.0f} | {100 * r['T_a@5']:.0f} | {100 * r['T_o@1']:.0f} | "
                     f"{r['top1_KLD']:.3f} | {r['top1_NSS']:.3f} | {r['centre_KLD']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, default=Path("models/sea-tiny"))
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", choices=["Seen", "Unseen"], default="Seen")
    p.add_argument("--vision", default=None, help="another vision file of the bundle (e.g. vision.int8.onnx)")
    p.add_argument("--subset", choices=["testset", "valset"], default="testset")
    p.add_argument("--beta", type=float, help="score the maps thresholded at β (default: before β)")
    p.add_argument("--limit", type=int)
    p.add_argument("--json", type=Path, help="write the full result (with per-image rows) here")
    p.add_argument("--per-action", action="store_true", help="also print the per-action Markdown table")
    a = p.parse_args(argv)
    res = evaluate(Bundle(a.bundle, vision_file=a.vision), a.data, a.split, limit=a.limit, subset=a.subset, beta=a.beta)
    print(format_table(res))
    if a.per_action:
        print(per_action_table(res))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
