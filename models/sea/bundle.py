"""A SEA bundle loaded through ONNX Runtime (the Python mirror of the server's model runtime).

    python -m sea.bundle strip-text SRC DST   # a copy without text.onnx: caption embeddings
                                              # instead (the server then refuses free text)
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

from . import tokenizer
from .common import caption
from .manifest import validate


class Bundle:
    """manifest + vision/text sessions + tokenizer + cached text embeddings of every valid pair."""

    def __init__(self, path: Path, vision_file: str | None = None, threads: int = 2):
        self.path = Path(path)
        self.manifest = validate(self.path)
        m = self.manifest
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        files = m["files"]
        self.vision = ort.InferenceSession(str(self.path / (vision_file or files["vision"]["path"])), opts, providers=["CPUExecutionProvider"])
        self.text = None
        if "text" in files:
            self.text = ort.InferenceSession(str(self.path / files["text"]["path"]), opts, providers=["CPUExecutionProvider"])
        self.tok = tokenizer.load(self.path / m["text"]["tokenizer"])
        actions = [a["label"] for a in m["actions"]]
        objects = [o["label"] for o in m["objects"]]
        self.pairs = [tuple(p) for p in m["pairs"]]
        self.pair_lookup = {p: i for i, p in enumerate(self.pairs)}
        self.pair_index = np.array([[actions.index(a), objects.index(o)] for a, o in self.pairs])
        self.grid = (m["grid"]["height"], m["grid"]["width"])
        if self.text is None:
            raw = np.fromfile(self.path / m["text"]["caption_embeds"], dtype="<f4")
            self.text_embeds = raw.reshape(len(self.pairs), -1)
        else:
            self.text_embeds = self.embed_texts([caption(a, o, m) for a, o in self.pairs])

    def embed_texts(self, texts: list[str]) -> np.ndarray:
        if self.text is None:
            raise ValueError(f"{self.path}: this bundle ships no text encoder (files.text)")
        ids = np.asarray(tokenizer.encode(self.tok, texts), np.int64)
        return self.text.run(["text_embeds"], {"input_ids": ids})[0]

    def run_vision(self, x: np.ndarray):
        return self.vision.run(["action_logits", "object_logits", "patch_embeds"], {"image": x})


def load_manifest(path: Path) -> dict:
    return json.loads((Path(path) / "manifest.json").read_text())


def strip_text(src: Path, dst: Path) -> Path:
    """Copies bundle `src` to `dst` without its text encoder: the captions' embeddings go to
    `caption_embeds.f32` (float32 little-endian, one row per pair) and `text.caption_embeds`.
    Such a bundle serves predictions and action/object queries; free-text queries are refused."""
    src, dst = Path(src), Path(dst)
    b = Bundle(src)
    if b.text is None:
        raise ValueError(f"{src}: already has no text encoder")
    m = json.loads((src / "manifest.json").read_text())
    text_file = m["files"].pop("text")["path"]
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(text_file))
    b.text_embeds.astype("<f4").tofile(dst / "caption_embeds.f32")
    m["text"]["caption_embeds"] = "caption_embeds.f32"
    (dst / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
    validate(dst)
    return dst


def main(argv=None) -> int:
    args = argv if argv is not None else sys.argv[1:]
    if len(args) != 3 or args[0] != "strip-text":
        print("usage: python -m sea.bundle strip-text SRC DST", file=sys.stderr)
        return 2
    print(strip_text(Path(args[1]), Path(args[2])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
