"""Synthetic AGD20K-layout dataset: procedurally rendered objects with parts.

    python -m sea.synth --out models/data/synth-agd20k [--seed 0] [--train-per-pair 100]

Writes exactly AGD20K's layout (`<Seen|Unseen>/trainset/{egocentric,exocentric}/<action>/<object>/*.jpg`,
`<Seen|Unseen>/testset/{egocentric,GT}/...`) plus `<split>/captions.json` (SEA captions), a
Seen validation set (`Seen/valset/`, same layout as the test set, for tuning) and, as
extensions real AGD20K does not have, `trainset/GT/` part masks (only the labelled dense-
supervision variant uses them), `<testset|valset>/masks/{object,part}/` (the whole object's
and the touched part's masks, blurred as the GT is: the evaluation's oracle baselines) and
`<split>/parts.json` (which part each pair touches: the part-discrimination figure).

Parts of one kind (`world.part_kind`) share a colour family and a texture across objects,
varied per object, so that what is learnt about a handle can reach an unseen object's handle.

As in AGD20K, egocentric images show the object alone: nothing in them says which of the
object's actions is meant. Exocentric images add a person's arm and hand touching the action's
part, with the action's gesture (`world.gesture`). Test GT is AGD20K's kind: a few points
annotated on the touched part, Gaussian-blurred. Image counts per pair are long-tailed
(`world.pair_weight`); the `--*-per-pair` numbers are means. Output is a pure function of the
seed and the counts (tested).
"""

from __future__ import annotations

import argparse
import json
import math
import zlib
from pathlib import Path

import numpy as np
from PIL import Image, ImageChops, ImageDraw, ImageFilter

from . import world

FORMAT = "synth-agd20k/3"
SIZES = [(320, 240), (288, 288), (240, 320), (352, 264)]
TOOLS = {"knife", "scissors", "axe", "hammer", "tennis_racket", "baseball_bat", "toothbrush"}
SKIN = [(224, 172, 140), (198, 134, 66), (141, 85, 36), (255, 205, 170), (170, 110, 80)]


def _rng(seed: int, *keys) -> np.random.Generator:
    """A generator keyed by (seed, keys): every image is independent of generation order."""
    words = [seed] + [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng(words)


def _ellipse_pts(cx, cy, rx, ry, n=32):
    return [(cx + rx * math.cos(t), cy + ry * math.sin(t)) for t in np.linspace(0, 2 * math.pi, n, endpoint=False)]


class _Pose:
    """Object-local → image coordinates (scale, rotation, translation)."""

    def __init__(self, cx, cy, scale, angle):
        self.cx, self.cy, self.s = cx, cy, scale
        self.c, self.sn = math.cos(angle), math.sin(angle)

    def __call__(self, pts):
        return [(self.cx + self.s * (x * self.c - y * self.sn), self.cy + self.s * (x * self.sn + y * self.c)) for x, y in pts]


def _draw_primitive(draw: ImageDraw.ImageDraw, prim, pose: _Pose, fill, outline=None):
    kind = prim[0]
    if kind == "poly":
        draw.polygon(pose(prim[1]), fill=fill, outline=outline)
    elif kind == "ellipse":
        draw.polygon(pose(_ellipse_pts(*prim[1:5])), fill=fill, outline=outline)
    elif kind == "ring":
        cx, cy, rx, ry, w = prim[1:6]
        pts = pose(_ellipse_pts(cx, cy, rx, ry))
        draw.line(pts + pts[:1], fill=fill, width=max(2, int(w * pose.s)), joint="curve")
    elif kind == "grid":
        x0, y0, x1, y1, nx, ny = prim[1:7]
        dx, dy = (x1 - x0) / nx, (y1 - y0) / ny
        for i in range(nx):
            for j in range(ny):
                ax, ay = x0 + i * dx + 0.12 * dx, y0 + j * dy + 0.12 * dy
                bx, by = ax + 0.76 * dx, ay + 0.76 * dy
                draw.polygon(pose([(ax, ay), (bx, ay), (bx, by), (ax, by)]), fill=fill)
    else:
        raise ValueError(f"unknown primitive {kind}")


def _hash_bytes(key: str) -> np.ndarray:
    return np.frombuffer(zlib.crc32(key.encode()).to_bytes(4, "little"), np.uint8).astype(int)


def _part_colour(rng, obj: str, part: str):
    """The part's colour: its kind's colour family (`world.part_kind`: a handle looks like a
    handle on every object), shifted per object class, with per-image jitter."""
    base = 40 + _hash_bytes(world.part_kind(part))[:3] * 175 // 255
    shift = _hash_bytes(f"{obj}/{part}")[:3] * 56 // 255 - 28
    return tuple(int(v) for v in np.clip(base + shift + rng.integers(-22, 23, 3), 0, 255))


# A kind's surface texture: plain, stripes (a handle's grip pattern) or dots; fixed per kind.
TEXTURES = ("plain", "stripes", "dots")


def part_texture(part: str) -> str:
    kind = world.part_kind(part)
    return "stripes" if kind == "handle" else TEXTURES[int(_hash_bytes(kind + "/texture")[0]) % len(TEXTURES)]


def _texture(img: Image.Image, part_mask: Image.Image, pose: "_Pose", texture: str, colour) -> None:
    """Draws the `texture` pattern (in the object's frame, so it turns with the object) in a darker
    shade of `colour`, inside `part_mask`."""
    if texture == "plain":
        return
    w, h = img.size
    pattern = Image.new("L", (w, h), 0)
    pd = ImageDraw.Draw(pattern)
    if texture == "stripes":
        for x in np.arange(-1.2, 1.2, 0.14):
            pd.polygon(pose([(x, -1.2), (x + 0.05, -1.2), (x + 0.05, 1.2), (x, 1.2)]), fill=255)
    else:
        for x in np.arange(-1.1, 1.1, 0.16):
            for y in np.arange(-1.1, 1.1, 0.16):
                pd.polygon(pose(_ellipse_pts(x, y, 0.035, 0.035, 8)), fill=255)
    dark = tuple(int(c * 0.62) for c in colour)
    img.paste(dark, (0, 0, w, h), ImageChops.multiply(pattern, part_mask))


def _background(rng, w, h) -> Image.Image:
    """Low-saturation blotches (floors, tables, walls) so objects and props stand out."""
    grey = rng.integers(70, 200, (4, 4, 1))
    small = np.clip(grey + rng.integers(-18, 19, (4, 4, 3)), 0, 255).astype(np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.BICUBIC)
    noise = rng.normal(0, 6, (h, w, 3))
    return Image.fromarray(np.clip(np.asarray(img, np.float32) + noise, 0, 255).astype(np.uint8))


def _clutter(draw, rng, w, h):
    for _ in range(int(rng.integers(2, 6))):
        g = int(rng.integers(60, 200))
        col = tuple(int(np.clip(g + rng.integers(-25, 25), 0, 255)) for _ in range(3))  # desaturated
        r = rng.uniform(0.04, 0.09) * min(w, h)
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        if rng.random() < 0.5:
            draw.ellipse([x - r, y - r * 0.7, x + r, y + r * 0.7], fill=col)
        else:
            draw.rectangle([x - r, y - r * 0.5, x + r, y + r * 0.5], fill=col)


def _hand(draw, rng, form: str, x: float, y: float, r: float, skin) -> None:
    """The hand at (x, y) in one of `world.HANDS`' forms."""
    if form == "grip":
        draw.ellipse([x - r, y - r, x + r, y + r], fill=skin)
    elif form == "pinch":
        for dx in (-0.7, 0.7):
            draw.ellipse([x + dx * r - 0.45 * r, y - 0.45 * r, x + dx * r + 0.45 * r, y + 0.45 * r], fill=skin)
    elif form == "palm":
        draw.rectangle([x - 1.2 * r, y - 0.55 * r, x + 1.2 * r, y + 0.55 * r], fill=skin)
    else:  # fist: a smaller, darker ball
        dark = tuple(int(c * 0.8) for c in skin)
        draw.ellipse([x - 0.7 * r, y - 0.7 * r, x + 0.7 * r, y + 0.7 * r], fill=dark)


def _arm_start(rng, side: str, w: int, h: int) -> tuple[float, float]:
    return {"bottom": (rng.uniform(0, w), h + 10), "top": (rng.uniform(0, w), -10),
            "left": (-10, rng.uniform(0, h)), "right": (w + 10, rng.uniform(0, h))}[side]


def point_gt(rng, part_mask: np.ndarray, sigma: float) -> np.ndarray:
    """AGD20K-style ground truth: 2–8 points on the part, Gaussian-blurred, max 1."""
    ys, xs = np.nonzero(part_mask > 128)
    pick = rng.integers(len(xs), size=int(rng.integers(2, 9)))
    yy, xx = np.mgrid[0:part_mask.shape[0], 0:part_mask.shape[1]].astype(np.float32)
    gt = np.zeros(part_mask.shape, np.float32)
    for k in pick:
        gt += np.exp(-((xx - xs[k]) ** 2 + (yy - ys[k]) ** 2) / (2 * sigma**2))
    return gt / gt.max()


def render(rng: np.random.Generator, action: str, obj: str, exo: bool, points: bool = False,
           oracles: bool = False):
    """One scene of `action` on `obj`: (RGB image, GT in [0,1]: the touched part's blurred mask,
    or with `points` blurred points on it); with `oracles` also {"object", "part"}: the whole
    object's and the touched part's masks blurred as the point GT is (the evaluation's oracle
    baselines; no model reads them)."""
    w, h = SIZES[int(rng.integers(len(SIZES)))]
    img = _background(rng, w, h)
    draw = ImageDraw.Draw(img)
    _clutter(draw, rng, w, h)

    scale = rng.uniform(0.26, 0.36) * min(w, h)
    angle = rng.uniform(-math.pi, math.pi) if obj in TOOLS else rng.uniform(-0.45, 0.45)
    pose = _Pose(rng.uniform(0.4, 0.6) * w, rng.uniform(0.4, 0.6) * h, scale, angle)
    parts = world.OBJECTS[obj]
    target = world.PAIRS[(action, obj)]
    masks = {}
    for part, prims in parts.items():
        col = _part_colour(rng, obj, part)
        m = Image.new("L", (w, h), 0)
        md = ImageDraw.Draw(m)
        for prim in prims:
            _draw_primitive(draw, prim, pose, col)
            _draw_primitive(md, prim, pose, 255)
        _texture(img, m, pose, part_texture(part), col)
        for other in masks.values():  # later parts occlude earlier ones
            np.minimum(other, 255 - np.asarray(m), out=other)
        masks[part] = np.asarray(m).copy()
    part_mask = masks[target]

    if exo:  # a person's arm and hand touching the part, with the action's gesture
        ys, xs = np.nonzero(part_mask > 128)
        k = int(rng.integers(len(xs)))
        hx, hy = float(xs[k]), float(ys[k])
        form, side = world.gesture(action)
        ex, ey = _arm_start(rng, side, w, h)
        skin = SKIN[int(rng.integers(len(SKIN)))]
        draw.line([(ex, ey), (hx, hy)], fill=skin, width=max(4, int(0.07 * min(w, h))))
        _hand(draw, rng, form, hx, hy, 0.06 * min(w, h), skin)

    sigma = 0.04 * min(w, h)
    gt = point_gt(rng, part_mask, sigma) if points else _blur(part_mask, 0.03 * min(w, h))
    if not oracles:
        return img, gt
    whole = np.maximum.reduce(list(masks.values()))
    return img, gt, {"object": _blur(whole, sigma), "part": _blur(part_mask, sigma)}


def _blur(mask: np.ndarray, sigma: float) -> np.ndarray:
    """A uint8 mask Gaussian-blurred, in [0,1] with max 1."""
    soft = np.asarray(Image.fromarray(mask).filter(ImageFilter.GaussianBlur(sigma)), np.float32)
    return soft / max(soft.max(), 1e-6)


def captions_for(action: str, obj: str, rng: np.random.Generator) -> list[str]:
    """Two SEA captions in different styles for one image."""
    part = world.phrase(world.PAIRS[(action, obj)])
    styles = rng.choice(len(world.CAPTION_STYLES), 2, replace=False)
    fill = dict(action=world.phrase(action), object=world.phrase(obj), part=part)
    return [world.CAPTION_STYLES[int(s)].format(**fill) for s in styles]


def counts(pairs: list[tuple[str, str]], mean: float, tail: float = 1.0) -> dict[tuple[str, str], int]:
    """Long-tailed images per pair averaging about `mean`: ∝ `world.pair_weight`^tail, at least 1."""
    w = {p: world.pair_weight(p[0]) ** tail for p in pairs}
    avg = sum(w.values()) / max(1, len(w))
    return {p: max(1, round(mean * v / avg)) for p, v in w.items()}


# subset -> ((view, which mean, tail), ...): test and validation counts are flatter (√ of the
# weights) so that every pair is scored; the validation set is Seen's only.
SUBSETS = {"trainset": (("egocentric", "train", 1.0), ("exocentric", "exo", 1.0)),
           "testset": (("egocentric", "test", 0.5),),
           "valset": (("egocentric", "val", 0.5),)}


def generate(out: Path, seed: int, train_per_pair: int, exo_per_pair: int, test_per_pair: int,
             val_per_pair: int | None = None) -> None:
    """Writes both splits under `out`."""
    means = {"train": train_per_pair, "exo": exo_per_pair, "test": test_per_pair,
             "val": test_per_pair // 2 if val_per_pair is None else val_per_pair}
    out.mkdir(parents=True, exist_ok=True)
    for split in ("Seen", "Unseen"):
        captions = []
        counter: dict[str, int] = {}
        for subset, views in SUBSETS.items():
            if subset == "valset" and (split != "Seen" or not means["val"]):
                continue
            pairs = world.split_pairs(split, subset)
            for view, which, tail in views:
                for (action, obj), count in counts(pairs, means[which], tail).items():
                    folder = out / split / subset / view / action / obj
                    folder.mkdir(parents=True, exist_ok=True)
                    for i in range(count):
                        rng = _rng(seed, split, subset, view, action, obj, i)
                        ego = view == "egocentric"
                        scored = ego and subset != "trainset"
                        img, gt, *oracle = render(rng, action, obj, exo=not ego, points=scored, oracles=scored)
                        counter[obj] = counter.get(obj, 0) + 1
                        stem = f"{obj}_{counter[obj]:06d}"
                        img.save(folder / f"{stem}.jpg", quality=90)
                        if ego:
                            maps = {"GT": gt, **{f"masks/{k}": v for k, v in (oracle[0] if oracle else {}).items()}}
                            for name, m in maps.items():
                                gt_dir = out / split / subset / name / action / obj
                                gt_dir.mkdir(parents=True, exist_ok=True)
                                Image.fromarray((m * 255).round().astype(np.uint8)).save(gt_dir / f"{stem}.png")
                            rel = f"{subset}/{view}/{action}/{obj}/{stem}.jpg"
                            captions.append({"image": rel, "action": action, "object": obj,
                                             "captions": captions_for(action, obj, rng)})
        (out / split / "captions.json").write_text(json.dumps({"format": "sea-captions/1", "images": captions}, indent=1))
        # Which part each pair touches (labels for the part-discrimination figure; no model reads them).
        parts = {f"{a}/{o}": world.PAIRS[(a, o)] for a, o in sorted({p for sub in SUBSETS for p in world.split_pairs(split, sub)})}
        (out / split / "parts.json").write_text(json.dumps({"format": "sea-parts/1", "pairs": parts}, indent=1))
    (out / "README.txt").write_text(
        "Synthetic AGD20K-layout data generated by `python -m sea.synth` (sea-serve). Not real images.\n"
        f"format {FORMAT} (no egocentric props, point GT, long-tailed counts, part kinds that look alike\n"
        "across objects, test object/part masks for oracle baselines)\n"
        f"seed={seed} mean per pair: train={means['train']} exo={means['exo']} test={means['test']} val={means['val']}\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-per-pair", type=int, default=30, help="mean egocentric training images per pair")
    p.add_argument("--exo-per-pair", type=int, default=15)
    p.add_argument("--test-per-pair", type=int, default=8)
    p.add_argument("--val-per-pair", type=int, default=4, help="Seen validation set (0: none)")
    a = p.parse_args(argv)
    generate(a.out, a.seed, a.train_per_pair, a.exo_per_pair, a.test_per_pair, a.val_per_pair)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
