"""A SEA bundle loaded through ONNX Runtime (the Python mirror of the server's model runtime)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from . import tokenizer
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
        self.text = ort.InferenceSession(str(self.path / files["text"]["path"]), opts, providers=["CPUExecutionProvider"])
        self.tok = tokenizer.load(self.path / m["text"]["tokenizer"])
        actions = [a["label"] for a in m["actions"]]
        objects = [o["label"] for o in m["objects"]]
        self.pairs = [tuple(p) for p in m["pairs"]]
        self.pair_lookup = {p: i for i, p in enumerate(self.pairs)}
        self.pair_index = np.array([[actions.index(a), objects.index(o)] for a, o in self.pairs])
        self.grid = (m["grid"]["height"], m["grid"]["width"])
        self.text_embeds = self.embed_texts([caption(m, a, o) for a, o in self.pairs])

    def embed_texts(self, texts: list[str]) -> np.ndarray:
        ids = np.asarray(tokenizer.encode(self.tok, texts), np.int64)
        return self.text.run(["text_embeds"], {"input_ids": ids})[0]

    def run_vision(self, x: np.ndarray):
        return self.vision.run(["action_logits", "object_logits", "patch_embeds"], {"image": x})


def caption(manifest: dict, action: str, obj: str) -> str:
    """The manifest's caption for a pair, with display phrases."""
    phrase_a = {a["label"]: a["phrase"] for a in manifest["actions"]}
    phrase_o = {o["label"]: o["phrase"] for o in manifest["objects"]}
    return manifest["captions"]["template"].format(action=phrase_a[action], object=phrase_o[obj])


def load_manifest(path: Path) -> dict:
    return json.loads((Path(path) / "manifest.json").read_text())
