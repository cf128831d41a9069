"""What training, export, the sweep and bundles share: the caption rule, the tokenizer of a
training split, checkpoints and seeding. Nothing here trains; PyTorch is imported only by
the functions that need it (`sea.bundle` runs without it)."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np

from . import tokenizer, world

TEMPLATE = "I will {action} the {object}"


def seed_everything(seed: int, threads: int) -> None:
    """Seeds Python, NumPy and PyTorch and makes PyTorch deterministic on `threads` threads."""
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def caption(action: str, obj: str, manifest: dict | None = None) -> str:
    """A pair's caption, the one rule: the caption template filled with the display phrases
    of the action and object labels — a bundle's manifest's (what the server uses), else
    `TEMPLATE` and `world.phrase` (what export writes into the manifest)."""
    if manifest is None:
        return TEMPLATE.format(action=world.phrase(action), object=world.phrase(obj))

    def phrase(kind: str, label: str) -> str:
        return next(x["phrase"] for x in manifest[kind] if x["label"] == label)

    return manifest["captions"]["template"].format(action=phrase("actions", action), object=phrase("objects", obj))


def build_tokenizer(cfg, split):
    """The tokenizer of the training set's captions and pairs (never the test set's)."""
    texts = []
    for a, o in split.pairs:
        texts.append(caption(a, o))
    for s in split.train_ego:
        texts.extend(s.captions)
    for style in world.CAPTION_STYLES:  # the styles' words, with every part name
        for a, o in split.pairs:
            part = world.PAIRS.get((a, o), "part")
            texts.append(style.format(action=world.phrase(a), object=world.phrase(o), part=world.phrase(part)))
    return tokenizer.build(cfg.text.tokenizer, texts, cfg.text.context_length)


def load_checkpoint(path: Path):
    """(model in eval mode, checkpoint dict, tokenizer) from a `checkpoint.pt`."""
    import torch
    from tokenizers import Tokenizer

    from .config import Config, _ns
    from .model import SEA

    ck = torch.load(path, map_location="cpu", weights_only=False)
    cfg = _ns(ck["config"])
    cfg.raw = ck["config"]
    assert isinstance(cfg, Config)
    model = SEA(cfg, len(ck["actions"]), len(ck["objects"]))
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model, ck, Tokenizer.from_str(ck["tokenizer"])
