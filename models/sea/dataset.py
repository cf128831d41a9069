"""Reads AGD20K's folder layout (real or synthetic) plus SEA captions.

    <root>/<Seen|Unseen>/trainset/{egocentric,exocentric}/<action>/<object>/*.jpg
    <root>/<Seen|Unseen>/testset/egocentric/<action>/<object>/*.jpg
    <root>/<Seen|Unseen>/testset/GT/<action>/<object>/<stem>.png
    <root>/<Seen|Unseen>/captions.json        (optional SEA captions; templates otherwise)
    <root>/<Seen|Unseen>/trainset/GT/...      (optional training masks; synthetic data has them)
    <root>/Seen/valset/{egocentric,GT}/...     (optional validation set, the test set's layout)
    <root>/<split>/<testset|valset>/masks/{object,part}/<action>/<object>/<stem>.png
                                               (optional oracle maps; synthetic data has them)
    <root>/<split>/parts.json                  (optional: the part each pair touches)

The vocabulary (actions, objects, pairs) is the training set's only, as AGD20K's protocol has
it: on the Unseen split the test objects are not in it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

IMAGE_EXTS = (".jpg", ".jpeg", ".png")


@dataclass
class Sample:
    """One image with its labels (and GT heatmap path when there is one)."""

    path: Path
    action: str
    obj: str
    gt: Path | None = None
    captions: list[str] = field(default_factory=list)
    masks: dict[str, Path] = field(default_factory=dict)  # "object"/"part" oracle maps (test only)


def _scan(folder: Path, gt_root: Path | None) -> list[Sample]:
    out = []
    if not folder.is_dir():
        return out
    for adir in sorted(p for p in folder.iterdir() if p.is_dir()):
        for odir in sorted(p for p in adir.iterdir() if p.is_dir()):
            for img in sorted(p for p in odir.iterdir() if p.suffix.lower() in IMAGE_EXTS):
                gt = None
                if gt_root is not None:
                    cand = gt_root / adir.name / odir.name / f"{img.stem}.png"
                    gt = cand if cand.exists() else None
                out.append(Sample(img, adir.name, odir.name, gt))
    return out


@dataclass
class Split:
    """A Seen or Unseen split: samples plus the vocabulary of its training folders."""

    root: Path
    name: str
    train_ego: list[Sample]
    train_exo: list[Sample]
    test: list[Sample]
    actions: list[str]
    objects: list[str]
    pairs: list[tuple[str, str]]
    parts: dict[tuple[str, str], str] = field(default_factory=dict)  # pair -> touched part, if known


def load_split(root: Path, name: str, test_subset: str = "testset") -> Split:
    """Scans `root/name` (`test` from `test_subset`: "testset" or "valset"); vocabularies are
    the training set's sorted folder names (AGD20K's class order)."""
    base = Path(root) / name
    if not base.is_dir():
        raise FileNotFoundError(f"{base}: no such split folder (expected AGD20K layout)")
    train_ego = _scan(base / "trainset" / "egocentric", base / "trainset" / "GT")
    train_exo = _scan(base / "trainset" / "exocentric", None)
    test = _scan(base / test_subset / "egocentric", base / test_subset / "GT")
    for s in test:
        for kind in ("object", "part"):
            m = base / test_subset / "masks" / kind / s.action / s.obj / f"{s.path.stem}.png"
            if m.exists():
                s.masks[kind] = m
    caps_file = base / "captions.json"
    if caps_file.exists():
        caps = {e["image"]: e["captions"] for e in json.loads(caps_file.read_text())["images"]}
        for s in train_ego + test:
            s.captions = caps.get(str(s.path.relative_to(base)), [])
    train = train_ego + train_exo
    actions = sorted({s.action for s in train})
    objects = sorted({s.obj for s in train})
    pairs = sorted({(s.action, s.obj) for s in train})
    parts_file = base / "parts.json"
    parts = {}
    if parts_file.exists():
        parts = {tuple(k.split("/", 1)): v for k, v in json.loads(parts_file.read_text())["pairs"].items()}
    return Split(Path(root), name, train_ego, train_exo, test, actions, objects, pairs, parts)


def load_image(path: Path, size: int) -> np.ndarray:
    """RGB uint8 [size,size,3]: whole image resized bilinearly, aspect not kept (the protocol)."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB").resize((size, size), Image.BILINEAR))


def load_gt(path: Path, size: int) -> np.ndarray:
    """GT heatmap in [0,1], [size,size] (grayscale PNG / 255, bilinear resize)."""
    with Image.open(path) as im:
        g = np.asarray(im.convert("L"), np.float32) / 255.0
    return np.asarray(Image.fromarray(g).resize((size, size), Image.BILINEAR))


def normalise(images_u8: np.ndarray, mean, std) -> np.ndarray:
    """[B,H,W,3] uint8 → [B,3,H,W] float32 with the manifest's mean/std."""
    x = images_u8.astype(np.float32) / 255.0
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))
