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
        # [O,P]: which pairs are each object's (the egocentric CAM's object classifier).
        self.object_pairs = torch.tensor([[o == po for _, po in self.pairs] for o in self.objects])
        caps = [s.captions or [caption(s.action, s.obj)] for s in ego]
        self.caption_ids = [torch.tensor(tokenizer.encode(tok, c)) for c in caps]
        self.bank: torch.Tensor | None = None  # [P,C] each pair's running part prototype (zero: unseen)

    @torch.no_grad()
    def prototype_bank(self, protos: torch.Tensor, pairs: torch.Tensor, momentum: float = 0.9) -> torch.Tensor:
        """Folds this step's prototypes into each pair's running mean and returns the bank
        ([P,C]; rows of pairs never seen are zero, every other row unit length)."""
        if self.bank is None:
            self.bank = torch.zeros(len(self.pairs), protos.shape[1])
        for proto, p in zip(F.normalize(protos, dim=-1), pairs.tolist()):
            seen = bool(self.bank[p].any())
            self.bank[p] = F.normalize(momentum * self.bank[p] + (1 - momentum) * proto, dim=0) if seen else proto
        return self.bank.clone()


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
    frozen = load_pretrained_backbones(model, cfg)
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
    recipe = getattr(cfg.loss, "recipe", "paper")
    assert recipe in ("paper", "locate"), recipe
    gen = torch.Generator().manual_seed(cfg.seed)
    mean, std = cfg.preprocess.mean, cfg.preprocess.std
    history = []
    start = time.time()
    step = 0
    for epoch in range(t.epochs):
        model.train()
        for m in frozen:
            m.eval()  # frozen encoders keep their batch-norm statistics too
        order = torch.randperm(n, generator=gen)
        for b in range(steps_per_epoch):
            if step == total:
                break
            idx = order[b * t.batch_size:(b + 1) * t.batch_size]
            flip = torch.rand(len(idx), generator=gen) < 0.5
            ego = torch.from_numpy(normalise(prep.ego[idx.numpy()], mean, std))
            ego = torch.where(flip.view(-1, 1, 1, 1), ego.flip(-1), ego)
            pair = prep.ego_pair[idx]
            k = t.exo_per_ego
            exo_idx = None
            if prep.exo is not None:
                # k exocentric images per egocentric one (drawn with replacement from its pair's),
                # ego-major: image b*k + j is the j-th of ego b.
                exo_idx = [prep.exo_by_pair[int(p)][int(j)] for p in pair
                           for j in torch.randint(len(prep.exo_by_pair[int(p)]), (k,), generator=gen)]
            step_losses = locate_losses if recipe == "locate" else paper_losses
            parts, stats = step_losses(model, prep, cfg, idx, ego, flip, pair, exo_idx, gen, epoch)
            loss = sum(getattr(w, name) * value for name, value in parts.items())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if t.clip_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, t.clip_grad_norm)
            opt.step()
            sched.step()
            step += 1
            rec = dict(step=step, epoch=epoch, loss=float(loss.detach()), **{k: float(v.detach()) for k, v in parts.items()}, **stats)
            history.append(rec)
            if step % 20 == 0 or step == total:
                terms = " ".join(f"{k} {v:.3f}" for k, v in rec.items() if k not in ("step", "epoch", "loss"))
                log(f"epoch {epoch + 1}/{t.epochs} step {step}/{total} loss {rec['loss']:.3f} ({terms}) {time.time() - start:.0f}s")
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "config": cfg.raw, "actions": prep.actions, "objects": prep.objects,
                "pairs": prep.pairs, "tokenizer": tok.to_str(), "data": str(data), "split": cfg.train.split,
                "train_seconds": time.time() - start}, out / "checkpoint.pt")
    (out / "train_log.json").write_text(json.dumps(history))
    return {"history": history, "seconds": time.time() - start}


def load_pretrained_backbones(model: SEA, cfg) -> list[torch.nn.Module]:
    """Loads `pretrained.backbones` (`sea.pretrain`'s encoders) into `model`, if set, and with
    `train.freeze_pretrained` freezes them; returns the frozen modules."""
    path = getattr(cfg.pretrained, "backbones", "")
    if not path:
        return []
    from .pretrain import backbone_prefixes

    state = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    result = model.load_state_dict(state, strict=False)
    assert not result.unexpected_keys, result.unexpected_keys
    assert not [k for k in result.missing_keys if k.startswith(backbone_prefixes())], "incomplete backbones file"
    if not getattr(cfg.train, "freeze_pretrained", False):
        return []
    for name, p in model.named_parameters():
        if name.startswith(backbone_prefixes()):
            p.requires_grad_(False)
    return [model.dino, model.clip.visual]


def _exo_views(prep, cfg, exo_idx):
    mean, std = cfg.preprocess.mean, cfg.preprocess.std
    return torch.from_numpy(normalise(prep.exo[exo_idx], mean, std))


def paper_losses(model, prep, cfg, idx, ego, flip, pair, exo_idx, gen, epoch) -> dict:
    """The paper's losses as its prose gives them (0.2.0's recipe; the dense variant adds L_map):
    L_cos between heatmap-pooled exocentric and egocentric embeddings, L_con between the
    egocentric one and the captions."""
    v_ego = model.view(ego)
    la, lo = model.classify([v_ego])
    loss_a = F.cross_entropy(la, prep.ego_action[idx])
    loss_o = F.cross_entropy(lo, prep.ego_object[idx])
    text_pairs = model.encode_text(prep.pair_ids)
    t_gt = text_pairs[pair]
    h_ego = minmax(patch_similarity(v_ego.patches, t_gt))
    e_ego = losses.heatmap_weighted_embedding(h_ego, v_ego.patches)
    loss_cos = torch.zeros(())
    if exo_idx is not None:
        k = cfg.train.exo_per_ego
        v_exo = model.view(_exo_views(prep, cfg, exo_idx))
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
    if prep.has_mask and cfg.loss.weights.map > 0:
        g = int(math.isqrt(h_ego.shape[1]))
        mask = prep.mask[idx].view(-1, g, g)
        mask = torch.where(flip.view(-1, 1, 1), mask.flip(-1), mask).flatten(1)
        loss_map = losses.map_loss(h_ego, mask)
    return dict(action=loss_a, object=loss_o, cos=loss_cos, con=loss_con, map=loss_map), {}


def locate_losses(model, prep, cfg, idx, ego, flip, pair, exo_idx, gen, epoch) -> dict:
    """LOCATE's weak supervision (models/README.md), keeping the paper's heatmap: the CAM of a
    caption is cos(text embedding, fused patch features).

    - `exo_cam`: pair cross-entropy of the exocentric CAMs (top-k pooled); `ego_cam`: object
      cross-entropy of the egocentric CAMs (log-sum-exp over each object's pairs);
    - `cos`: the part prototype: k-means (`loss.clusters`) over the descriptors where the
      exocentric CAM of the pair exceeds `loss.cam_threshold`, the cluster whose similarity map
      on the egocentric image best matches its saliency (the SEF [CLS] attention) — then the
      hinge between it and the egocentric CAM-pooled descriptors. Descriptors are the DINO
      patch embedding's outputs (local), under stop-gradient: only the map can move;
    - `concentration`: the egocentric CAM's spatial variance;
    - `action`/`object`: the SEF heads, as in the paper (the captions).
    Ablation switches, off by default (models/README.md): `loss.selection: evidence`,
    `loss.weights.pair_contrast`, `loss.weights.exo_action`. No mask or point label is read."""
    L = cfg.loss
    k = cfg.train.exo_per_ego
    n = len(idx)
    v_ego = model.view(ego)
    la, lo, attn = model.classify([v_ego], attention=True)
    loss_a = F.cross_entropy(la, prep.ego_action[idx])
    loss_o = F.cross_entropy(lo, prep.ego_object[idx])
    text_pairs = model.encode_text(prep.pair_ids)
    maps_ego = losses.cam(v_ego.patches, text_pairs)  # [B,N,P]
    ego_logits = losses.group_logits(losses.cam_logits(maps_ego, L.cam_scale, L.cam_top), prep.object_pairs)
    loss_ego_cam = F.cross_entropy(ego_logits, prep.ego_object[idx])
    h_ego = minmax(maps_ego[torch.arange(n), :, pair])  # the served map of the caption, before β
    loss_exo_cam = loss_proto = torch.zeros(())
    stats = {}
    extra = {name: torch.zeros(()) for name in ("pair_contrast", "exo_action") if getattr(cfg.loss.weights, name, 0) > 0}
    if exo_idx is not None:
        v_exo = model.view(_exo_views(prep, cfg, exo_idx))
        per_ego = lambda x: x.view(n, k, *x.shape[1:])  # noqa: E731
        views = [ViewFeatures(per_ego(v_exo.dino)[:, j], per_ego(v_exo.patches)[:, j]) for j in range(k)]
        ja, jo = model.classify([*views, v_ego])
        loss_a = 0.5 * (loss_a + F.cross_entropy(ja, prep.ego_action[idx]))
        loss_o = 0.5 * (loss_o + F.cross_entropy(jo, prep.ego_object[idx]))
        maps_exo = losses.cam(v_exo.patches, text_pairs)
        pair_k = pair.repeat_interleave(k)
        exo_logits = losses.cam_logits(maps_exo, L.cam_scale, L.cam_top)
        loss_exo_cam = F.cross_entropy(exo_logits, pair_k)
        if getattr(cfg.loss.weights, "exo_action", 0) > 0:
            # Among the object's own pairs only: what tells its actions apart (where the hand is).
            own = prep.object_pairs[prep.ego_object[idx]].repeat_interleave(k, 0)  # [B*k,P]
            extra["exo_action"] = F.cross_entropy(exo_logits.masked_fill(~own, float("-inf")), pair_k)
        if epoch >= L.prototype_after_epochs:
            # Descriptors: the patch embedding's outputs (`stem`, local reach) or the DINO
            # branch's last tokens (`tokens`, which mix the whole image; the ablation).
            # Standardised per channel over the step's patches, then L2-normalised, so that a
            # cosine says "looks alike" (raw, every patch's descriptor is alike: cos > 0.5).
            raw_ego, raw_exo = (v_ego.local, v_exo.local) if L.descriptors == "stem" else (v_ego.dino, v_exo.dino)
            with torch.no_grad():
                both = torch.cat([raw_ego.flatten(0, 1), raw_exo.flatten(0, 1)])
                mu, sd = both.mean(0), both.std(0) + 1e-6
                desc_ego, desc_exo = (F.normalize((r - mu) / sd, dim=-1) for r in (raw_ego, raw_exo))
            if L.saliency == "attention":  # the SEF [CLS] token's attention over the egocentric patches
                saliency = attn.detach()
            else:  # "object_cam": the mean CAM of the object's pairs (what the object CE trains)
                groups = prep.object_pairs[prep.ego_object[idx]].float()  # [B,P]
                saliency = (maps_ego.detach() * groups[:, None]).sum(-1) / groups.sum(-1, keepdim=True)
            protos, rows, best = part_prototypes(cfg, maps_exo, pair_k, desc_exo, desc_ego, saliency)
            stats = {"prototypes": len(rows) / n, "part_score": float(best.mean())}
            if rows:
                e = losses.pooled(h_ego[rows], desc_ego[rows])
                loss_proto = losses.prototype_hinge(e, protos, L.prototype_margin)
                if getattr(cfg.loss.weights, "pair_contrast", 0) > 0:
                    bank = prep.prototype_bank(protos, pair[rows])
                    extra["pair_contrast"] = losses.pair_contrast(
                        minmax_maps(maps_ego), desc_ego, bank, prep.object_pairs[prep.ego_object[idx]],
                        getattr(L, "pair_temperature", 0.1))
    return dict(action=loss_a, object=loss_o, exo_cam=loss_exo_cam, ego_cam=loss_ego_cam, cos=loss_proto,
                concentration=losses.concentration(h_ego, model.grid), **extra), stats


def minmax_maps(maps: torch.Tensor) -> torch.Tensor:
    """Each pair's map min-max normalised over the patches: [B,N,P] → [B,N,P]."""
    lo, hi = maps.amin(1, keepdim=True), maps.amax(1, keepdim=True)
    return (maps - lo) / (hi - lo + 1e-6)


@torch.no_grad()
def part_prototypes(cfg, maps_exo, pair_k, desc_exo, desc_ego, saliency):
    """One part prototype per egocentric image whose exocentric CAM region clusters into a part
    that scores ≥ `loss.part_threshold` (LOCATE's selection); returns (prototypes [R,C], rows,
    every image's best part score [B])."""
    L = cfg.loss
    cam_exo = minmax(maps_exo[torch.arange(len(pair_k)), :, pair_k])  # [B*k,N]
    n = len(desc_ego)
    c = cam_exo.view(n, -1)  # each egocentric image's k exocentric CAMs, side by side
    d = desc_exo.reshape(n, c.shape[1], -1)
    valid = c > L.cam_threshold
    enough = valid.sum(1) >= L.clusters
    cent = losses.kmeans(d, valid, c.argmax(1), L.clusters)
    if getattr(L, "selection", "saliency") == "evidence":
        score = losses.evidence_score(cent, d, valid, c, desc_ego)
    else:  # LOCATE's: the cluster whose egocentric similarity map best matches the saliency
        score = losses.part_score(cent, desc_ego, saliency)  # [B,clusters]
    best = score.max(1)
    rows = (enough & (best.values >= L.part_threshold)).nonzero().flatten()
    return cent[rows, best.indices[rows]], rows.tolist(), best.values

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
