"""Quick checks of a checkpoint in PyTorch, before (or instead of) export and a long training.

    python -m sea.probe --checkpoint build/x/checkpoint.pt --data data/synth-agd20k --split Seen [--subset valset]

Scores, on the split's test (or validation) images: the map of the ground-truth action's
best pair (the ground-truth pair when the model knows it), the SEF [CLS] token's attention
over the egocentric patches used as a heatmap (is there objectness, wired or not?), and the
uniform, centre and mask-oracle baselines; plus part discrimination. Same metrics as
`sea.eval`, in minutes on CPU; not a substitute for it (it does not run the exported files).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from . import metrics, tokenizer
from .common import caption, load_checkpoint
from .dataset import load_gt, load_image, load_split, normalise
from .model import minmax, patch_similarity


@torch.no_grad()
def probe(checkpoint: Path, data: Path, split: str, subset: str = "testset", limit: int | None = None,
          batch: int = 32) -> dict:
    model, ck, tok = load_checkpoint(checkpoint)
    cfg = model.cfg
    sp = load_split(data, split, subset)
    test = [s for s in sp.test if s.gt is not None][:limit]
    pairs = [tuple(p) for p in ck["pairs"]]
    actions, objects = ck["actions"], ck["objects"]
    text = model.encode_text(torch.tensor(tokenizer.encode(tok, [caption(a, o) for a, o in pairs])))
    g = model.grid
    sums: dict[str, list[float]] = defaultdict(list)
    centre, uniform = metrics.centre_gaussian(), metrics.uniform()
    for start in range(0, len(test), batch):
        chunk = test[start:start + batch]
        x = torch.from_numpy(normalise(np.stack([load_image(s.path, cfg.image_size) for s in chunk]),
                                       cfg.preprocess.mean, cfg.preprocess.std))
        v = model.view(x)
        la, lo, attn = model.classify([v], attention=True)
        score = la.softmax(-1)[:, [actions.index(a) for a, _ in pairs]] * lo.softmax(-1)[:, [objects.index(o) for _, o in pairs]]
        for i, s in enumerate(chunk):
            gt = load_gt(s.gt, metrics.SIZE)

            def pair_of(action):
                if (action, s.obj) in pairs:
                    return pairs.index((action, s.obj))
                cand = [j for j, (a, _) in enumerate(pairs) if a == action]
                return max(cand, key=lambda j: (float(score[i, j]), -j)) if cand else None

            def map_of(j):
                m = minmax(patch_similarity(v.patches[i:i + 1], text[j:j + 1]))[0].view(g, g).double().numpy()
                return metrics.to_eval_map(m)

            def put(name, m):
                for k, val in metrics.heatmap_metrics(m, gt).items():
                    sums[f"{name}_{k}"].append(val)

            own = pair_of(s.action)
            if own is not None:
                put("action", map_of(own))
                rivals = [a for (a, o), part in sp.parts.items()
                          if o == s.obj and a != s.action and part != sp.parts.get((s.action, s.obj))]
                kld = metrics.heatmap_metrics(map_of(own), gt)["KLD"]
                wins = [metrics.win(kld, metrics.heatmap_metrics(map_of(j), gt)["KLD"])
                        for j in (pair_of(a) for a in rivals) if j is not None]
                if wins:
                    sums["part_discrimination"].append(float(np.mean(wins)))
            put("cls_attention", metrics.to_eval_map(attn[i].view(g, g).double().numpy()))
            put("uniform", uniform)
            put("centre", centre)
            for kind, path in s.masks.items():
                put(f"{kind}_mask", load_gt(path, metrics.SIZE))
    return {"checkpoint": str(checkpoint), "split": split, "subset": subset, "images": len(test),
            **{k: float(np.mean(v)) for k, v in sums.items()}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", choices=["Seen", "Unseen"], default="Seen")
    p.add_argument("--subset", choices=["testset", "valset"], default="testset")
    p.add_argument("--limit", type=int)
    a = p.parse_args(argv)
    print(json.dumps(probe(a.checkpoint, a.data, a.split, a.subset, a.limit), indent=1))


if __name__ == "__main__":
    main()
