"""Trains a SEA network on an AGD20K-layout split.

    python -m sea.train --config tiny --data models/data/synth-agd20k --out models/build/sea-tiny

Seeded and deterministic on CPU (same seed, data and thread count → same weights). Writes
`checkpoint.pt` (weights, config, vocabularies, tokenizer) and `train_log.json` (loss curve).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import yaml

from . import losses, tokenizer
# load_checkpoint is re-exported: models/tests import it (and build_tokenizer) from here.
from .common import build_tokenizer, caption, load_checkpoint, seed_everything  # noqa: F401
from .config import load_config
from .dataset import load_gt, load_image, load_split, normalise
from .model import SEA, ViewFeatures, minmax, patch_similarity


class Prepared:
    """A split decoded once into tensors at the model's input size."""

    def __init__(self, split, cfg, tok, limit_per_pair: int | None = None):
        size = cfg.image_size
        grid = size // cfg.model.dino["patch_size"]
        self.actions, self.objects, self.pairs = split.actions, split.objects, split.pairs
        pair_index = {p: i for i, p in enumerate(self.pairs)}
        ego = split.train_ego
        if limit_per_pair:
            seen: dict = {}
            ego = [s for s in ego if seen.setdefault((s.action, s.obj), []).append(s) or len(seen[(s.action, s.obj)]) <= limit_per_pair]
        self.ego = np.stack([load_image(s.path, size) for s in ego])
        self.ego_pair = torch.tensor([pair_index[(s.action, s.obj)] for s in ego])
        self.ego_action = torch.tensor([self.actions.index(s.action) for s in ego])
        self.ego_object = torch.tensor([self.objects.index(s.obj) for s in ego])
        self.has_mask = cfg.loss.weights.map > 0 and all(s.gt is not None for s in ego)
        if self.has_mask:
            m = torch.from_numpy(np.stack([load_gt(s.gt, size) for s in ego]))
            self.mask = F.adaptive_avg_pool2d(m.unsqueeze(1), grid).flatten(1)  # [B, N]
        exo = split.train_exo
        self.exo = np.stack([load_image(s.path, size) for s in exo]) if exo else None
        self.exo_by_pair: dict[int, list[int]] = {}
        for i, s in enumerate(exo):
            self.exo_by_pair.setdefault(pair_index[(s.action, s.obj)], []).append(i)
        self.pair_ids = torch.tensor(tokenizer.encode(tok, [caption(a, o) for a, o in self.pairs]))
        caps = [s.captions or [caption(s.action, s.obj)] for s in ego]
        self.caption_ids = [torch.tensor(tokenizer.encode(tok, c)) for c in caps]


def train(cfg, data: Path, out: Path, limit_per_pair: int | None = None, log=print,
          max_steps: int | None = None) -> dict:
    """Trains `cfg` on `data` into `out`; `limit_per_pair` and `max_steps` cut a smoke run short."""
    seed_everything(cfg.seed, cfg.train.threads)
    split = load_split(data, cfg.train.split)
    tok = build_tokenizer(cfg, split)
    cfg.text.vocab_size = tokenizer.vocab_size(tok)
    cfg.raw["text"]["vocab_size"] = cfg.text.vocab_size
    prep = Prepared(split, cfg, tok, limit_per_pair)
    model = SEA(cfg, len(prep.actions), len(prep.objects))
    params = [p for p in model.parameters() if p.requires_grad]
    t = cfg.train
    # The paper: SGD, lr 1e-3, weight decay 5e-4, batch 16, 20 epochs (`base`). Momentum, a
    # warm-up, cosine decay and gradient clipping are additions, each a config key (`tiny`
    # needs them to train from scratch; models/README.md).
    if t.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=t.lr, momentum=t.momentum, weight_decay=t.weight_decay)
    else:
        opt = torch.optim.AdamW(params, lr=t.lr, weight_decay=t.weight_decay)
    n = len(prep.ego)
    steps_per_epoch = math.ceil(n / t.batch_size)
    total = steps_per_epoch * t.epochs
    if max_steps:
        total = min(total, max_steps)
    assert t.schedule in ("constant", "cosine"), t.schedule
    decay = (lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total))) if t.schedule == "cosine" else (lambda s: 1.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / max(1, t.warmup_steps)) * decay(s))
    w = cfg.loss.weights
    gen = torch.Generator().manual_seed(cfg.seed)
    mean, std = cfg.preprocess.mean, cfg.preprocess.std
    history = []
    start = time.time()
    step = 0
    for epoch in range(t.epochs):
        model.train()
        order = torch.randperm(n, generator=gen)
        for b in range(steps_per_epoch):
            if step == total:
                break
            idx = order[b * t.batch_size:(b + 1) * t.batch_size]
            flip = torch.rand(len(idx), generator=gen) < 0.5
            ego = torch.from_numpy(normalise(prep.ego[idx.numpy()], mean, std))
            ego = torch.where(flip.view(-1, 1, 1, 1), ego.flip(-1), ego)
            pair = prep.ego_pair[idx]
            v_ego = model.view(ego)
            la, lo = model.classify([v_ego])
            loss_a = F.cross_entropy(la, prep.ego_action[idx])
            loss_o = F.cross_entropy(lo, prep.ego_object[idx])
            text_pairs = model.encode_text(prep.pair_ids)
            t_gt = text_pairs[pair]
            h_ego = minmax(patch_similarity(v_ego.patches, t_gt))
            e_ego = losses.heatmap_weighted_embedding(h_ego, v_ego.patches)
            loss_cos = torch.zeros(())
            if prep.exo is not None:
                # k exocentric images per egocentric one (drawn with replacement from its pair's),
                # ego-major: image b*k + j is the j-th of ego b.
                k = t.exo_per_ego
                exo_idx = [prep.exo_by_pair[int(p)][int(j)] for p in pair
                           for j in torch.randint(len(prep.exo_by_pair[int(p)]), (k,), generator=gen)]
                exo = torch.from_numpy(normalise(prep.exo[exo_idx], mean, std))
                v_exo = model.view(exo)
                per_ego = lambda x: x.view(len(idx), k, *x.shape[1:])  # noqa: E731
                views = [ViewFeatures(per_ego(v_exo.dino)[:, j], per_ego(v_exo.patches)[:, j]) for j in range(k)]
                ja, jo = model.classify([*views, v_ego])
                loss_a = 0.5 * (loss_a + F.cross_entropy(ja, prep.ego_action[idx]))
                loss_o = 0.5 * (loss_o + F.cross_entropy(jo, prep.ego_object[idx]))
                h_exo = minmax(patch_similarity(v_exo.patches, t_gt.repeat_interleave(k, 0)))
                # The paper's averaging: the k exocentric embeddings' mean is e_exo.
                e_exo = per_ego(losses.heatmap_weighted_embedding(h_exo, v_exo.patches)).mean(1)
                loss_cos = losses.cosine_margin(e_exo, e_ego, cfg.loss.alpha)
            caps = torch.stack([prep.caption_ids[int(i)][int(torch.randint(len(prep.caption_ids[int(i)]), (1,), generator=gen))] for i in idx])
            loss_con = losses.contrastive(e_ego, model.encode_text(caps), pair[:, None] == pair[None, :], cfg.loss.con_temperature, cfg.loss.con_eps)
            loss_map = torch.zeros(())
            if prep.has_mask and w.map > 0:
                g = int(math.isqrt(h_ego.shape[1]))
                mask = prep.mask[idx].view(-1, g, g)
                mask = torch.where(flip.view(-1, 1, 1), mask.flip(-1), mask).flatten(1)
                loss_map = losses.map_loss(h_ego, mask)
            loss = w.action * loss_a + w.object * loss_o + w.cos * loss_cos + w.con * loss_con + w.map * loss_map
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if t.clip_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, t.clip_grad_norm)
            opt.step()
            sched.step()
            step += 1
            parts = dict(loss=loss, action=loss_a, object=loss_o, cos=loss_cos, con=loss_con, map=loss_map)
            rec = dict(step=step, epoch=epoch, **{k: float(v.detach()) for k, v in parts.items()})
            history.append(rec)
            if step % 20 == 0 or step == total:
                log(f"epoch {epoch + 1}/{t.epochs} step {step}/{total} loss {rec['loss']:.3f} "
                    f"(act {rec['action']:.3f} obj {rec['object']:.3f} cos {rec['cos']:.3f} con {rec['con']:.3f} "
                    f"map {rec['map']:.3f}) {time.time() - start:.0f}s")
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "config": cfg.raw, "actions": prep.actions, "objects": prep.objects,
                "pairs": prep.pairs, "tokenizer": tok.to_str(), "data": str(data), "split": cfg.train.split,
                "train_seconds": time.time() - start}, out / "checkpoint.pt")
    (out / "train_log.json").write_text(json.dumps(history))
    return {"history": history, "seconds": time.time() - start}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="tiny")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", choices=["Seen", "Unseen"])
    p.add_argument("--epochs", type=int)
    p.add_argument("--limit-per-pair", type=int, help="use at most N egocentric images per pair (smoke runs)")
    p.add_argument("--max-steps", type=int, help="stop after N optimiser steps (smoke runs)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. loss.weights.map=1 (the dense-supervision variant)")
    p.add_argument("--pretrained-dino", default=None,
                   help="timm model name, or a weights file (timm's, or DINO's released backbone .pth)")
    p.add_argument("--pretrained-clip", default=None,
                   help="open_clip pretrained tag, or a weights file (open_clip's, or OpenAI's released .pt)")
    return p


def overrides(a: argparse.Namespace) -> dict:
    """The config overrides the command line asks for."""
    over = {}
    if a.split:
        over["train.split"] = a.split
    if a.epochs:
        over["train.epochs"] = a.epochs
    if a.pretrained_dino:
        over["pretrained.dino"] = a.pretrained_dino
    if a.pretrained_clip:
        over["pretrained.clip"] = a.pretrained_clip
    for item in a.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item}: expected KEY=VALUE")
        over[key] = yaml.safe_load(value)
    return over


def main(argv=None) -> None:
    a = parser().parse_args(argv)
    cfg = load_config(a.config, overrides(a))
    r = train(cfg, a.data, a.out, a.limit_per_pair, max_steps=a.max_steps)
    print(f"trained in {r['seconds']:.0f}s; first loss {r['history'][0]['loss']:.3f}, last {r['history'][-1]['loss']:.3f}")


if __name__ == "__main__":
    main()
