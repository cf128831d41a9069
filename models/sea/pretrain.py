"""Self-supervised pretraining of the tiny backbones by masked image modelling, before the
weak losses (the paper freezes pretrained DINO and CLIP; `tiny` has none to freeze).

    python -m sea.pretrain --config tiny --data data/synth-agd20k --out build/mim [--epochs 15]
    python -m sea.train ... --set pretrained.backbones=build/mim/backbones.pt [--set train.freeze_pretrained=true]

SimMIM's recipe (Xie et al., 2022), on the DINO and CLIP image encoders of the same network
`sea.train` builds: a random 60 % of the patches are blanked in the input (set to the
normalised mean, so the conv stems cannot see them), both encoders run on the whole image,
and a linear head per encoder predicts the blanked patches' pixels, normalised per patch as
MAE does; the loss is their mean squared error. Only images are read (the split's
egocentric and exocentric training images, flipped at random): no label of any kind.
Writes `backbones.pt` (the encoders' weights, by their `SEA` names) and `pretrain_log.json`.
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
from torch import nn

from .common import seed_everything
from .config import load_config
from .dataset import load_image, load_split, normalise
from .model import SEA


def backbone_prefixes() -> tuple[str, ...]:
    """The `SEA` state-dict prefixes this pretraining writes (and `sea.train` freezes)."""
    return ("dino.", "clip.visual.")


def patchify(images: torch.Tensor, patch: int) -> torch.Tensor:
    """[B,3,H,W] → [B,N,patch·patch·3] in the patch grid's row-major order."""
    b, c, h, w = images.shape
    x = images.view(b, c, h // patch, patch, w // patch, patch)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(b, (h // patch) * (w // patch), patch * patch * c)


def masked_loss(pred: torch.Tensor, images: torch.Tensor, mask: torch.Tensor, patch: int) -> torch.Tensor:
    """MSE over the masked patches [B,N] of per-patch normalised pixel targets."""
    target = patchify(images, patch)
    target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6).sqrt()
    err = ((pred - target) ** 2).mean(-1)
    return (err * mask).sum() / mask.sum().clamp_min(1)


def pretrain(cfg, data: Path, out: Path, epochs: int, mask_ratio: float = 0.6, log=print) -> dict:
    seed_everything(cfg.seed, cfg.train.threads)
    split = load_split(data, cfg.train.split)
    images = np.stack([load_image(s.path, cfg.image_size) for s in split.train_ego + split.train_exo])
    cfg.text.vocab_size = 1  # the text encoder is built, not trained
    model = SEA(cfg, 1, 1)
    patch = cfg.model.dino["patch_size"]
    n_patches = model.grid * model.grid
    heads = nn.ModuleDict({"dino": nn.Linear(model.dino.embed_dim, patch * patch * 3),
                           "clip": nn.Linear(model.clip.visual.proj.shape[0], patch * patch * 3)})
    params = [p for n, p in model.named_parameters() if n.startswith(backbone_prefixes())] + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    steps_per_epoch = math.ceil(len(images) / cfg.train.batch_size)
    total = steps_per_epoch * epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / cfg.train.warmup_steps) * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    gen = torch.Generator().manual_seed(cfg.seed)
    history, start, step = [], time.time(), 0
    model.train()
    for epoch in range(epochs):
        order = torch.randperm(len(images), generator=gen)
        for b in range(steps_per_epoch):
            idx = order[b * cfg.train.batch_size:(b + 1) * cfg.train.batch_size]
            x = torch.from_numpy(normalise(images[idx.numpy()], cfg.preprocess.mean, cfg.preprocess.std))
            flip = torch.rand(len(idx), generator=gen) < 0.5
            x = torch.where(flip.view(-1, 1, 1, 1), x.flip(-1), x)
            mask = (torch.rand(len(idx), n_patches, generator=gen) < mask_ratio).float()
            pixel_mask = F.interpolate(mask.view(-1, 1, model.grid, model.grid), scale_factor=patch, mode="nearest")
            d = model.dino
            fd = d.norm(d.blocks(d.norm_pre(d._pos_embed(d.patch_embed(x * (1 - pixel_mask))))))[:, d.num_prefix_tokens:]
            _, fc = model.clip.visual(x * (1 - pixel_mask) * model.clip_scale + model.clip_shift)
            parts = {"dino": masked_loss(heads["dino"](fd), x, mask, patch),
                     "clip": masked_loss(heads["clip"](fc), x, mask, patch)}
            loss = parts["dino"] + parts["clip"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.train.clip_grad_norm)
            opt.step()
            sched.step()
            step += 1
            history.append({"step": step, "epoch": epoch, **{k: float(v.detach()) for k, v in parts.items()}})
            if step % 50 == 0 or step == total:
                log(f"epoch {epoch + 1}/{epochs} step {step}/{total} dino {parts['dino']:.3f} clip {parts['clip']:.3f} "
                    f"{time.time() - start:.0f}s")
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v for k, v in model.state_dict().items() if k.startswith(backbone_prefixes())}
    torch.save({"state_dict": state, "config": cfg.raw, "images": len(images), "epochs": epochs,
                "mask_ratio": mask_ratio}, out / "backbones.pt")
    (out / "pretrain_log.json").write_text(json.dumps(history))
    return {"history": history, "seconds": time.time() - start}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="tiny")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", choices=["Seen", "Unseen"], default="Seen")
    p.add_argument("--epochs", type=int, default=15)
    p.add_argument("--mask-ratio", type=float, default=0.6)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    cfg = load_config(a.config, {"train.split": a.split, "train.threads": a.threads})
    r = pretrain(cfg, a.data, a.out, a.epochs, a.mask_ratio)
    h = r["history"]
    print(f"pretrained in {r['seconds']:.0f}s; dino {h[0]['dino']:.3f} -> {h[-1]['dino']:.3f}, "
          f"clip {h[0]['clip']:.3f} -> {h[-1]['clip']:.3f}")


if __name__ == "__main__":
    main()
