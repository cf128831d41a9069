"""The minimum decode work any JPEG-in server must do per image, on one core: Pillow
(libjpeg-turbo) decodes with DCT scaling (`draft`) and resizes with the same antialiased
bilinear filter to the model's input, then makes the normalised float tensor. Median ms of
N runs per image and variant:
  same-scale    draft to twice the model's side: the DCT scale sea-serve decodes at;
  pillow-draft  draft to the model's side (Pillow's own rule: fewer pixels, a coarser input).
    python bench/floor.py MODEL_DIR IMAGE... [--n 60]"""

import argparse
import io
import json
import statistics
import time
from pathlib import Path

import numpy as np
from PIL import Image


def tensor(data: bytes, size: tuple[int, int], draft: tuple[int, int], mean, std) -> np.ndarray:
    im = Image.open(io.BytesIO(data))
    im.draft("RGB", draft)
    im = im.convert("RGB").resize(size, Image.BILINEAR)
    x = (np.asarray(im, dtype=np.float32) / 255.0 - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("model", type=Path)
    p.add_argument("images", nargs="+", type=Path)
    p.add_argument("--n", type=int, default=60)
    a = p.parse_args()
    pre = json.loads((a.model / "manifest.json").read_text())["preprocess"]
    size = (pre["width"], pre["height"])
    mean, std = np.array(pre["mean"], np.float32), np.array(pre["std"], np.float32)
    print("image,variant,ms")
    for img in a.images:
        data = img.read_bytes()
        for variant, draft in (("same-scale", (2 * size[0], 2 * size[1])), ("pillow-draft", size)):
            times = []
            for _ in range(a.n + 5):
                t = time.perf_counter()
                tensor(data, size, draft, mean, std)
                times.append(time.perf_counter() - t)
            print(f"{img.stem},{variant},{statistics.median(times[5:]) * 1000:.3f}")


if __name__ == "__main__":
    main()
