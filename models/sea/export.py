"""Exports a trained checkpoint to a bundle directory the server loads (docs/model-bundle.md).

    python -m sea.export --checkpoint models/build/sea-tiny/checkpoint.pt --out models/sea-tiny \
        --golden-data models/data/synth-agd20k [--int8] [--metrics "MODEL=eval.json" ...]
    python -m sea.export --config base --random-init --out models/build/sea-base   # paper shapes
    python -m sea.export --samples-only --out models/sea-tiny --golden-data models/data/synth-agd20k

Writes vision.onnx, text.onnx, tokenizer.json, manifest.json, golden/ (a few images with
their preprocessed tensors and PyTorch's outputs) and samples/ (a few test images the web
page offers, listed in the manifest's `samples`), then checks ONNX Runtime against PyTorch.
`--samples-only` (re)writes samples/ of an existing bundle and its manifest entry alone,
the rest of the manifest byte for byte as it was.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import torch

from . import predict, tokenizer, world
from .config import load_config
from .dataset import load_image, load_split, normalise
from .manifest import MAX_SAMPLE_BYTES, MAX_SAMPLES, sha256, validate
from .model import SEA, TextEncoder
from .common import TEMPLATE, build_tokenizer, caption, load_checkpoint, seed_everything

OPSET = 17
PARITY_TOL = 1e-4


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def export_onnx(model: SEA, out: Path, batch_example: int = 2) -> None:
    """vision.onnx (dynamic batch) and text.onnx (dynamic N), legacy exporter, opset 17."""
    cfg = model.cfg
    torch.backends.mha.set_fastpath_enabled(False)  # the fused MHA op has no ONNX export
    try:
        image = torch.randn(batch_example, 3, cfg.image_size, cfg.image_size)
        torch.onnx.export(model, (image,), str(out / "vision.onnx"), dynamo=False, opset_version=OPSET,
                          input_names=["image"], output_names=["action_logits", "object_logits", "patch_embeds"],
                          dynamic_axes={"image": {0: "batch"}, "action_logits": {0: "batch"},
                                        "object_logits": {0: "batch"}, "patch_embeds": {0: "batch"}})
        ids = torch.zeros(3, cfg.text.context_length, dtype=torch.long)
        ids[:, 0], ids[:, 1] = 1, cfg.text.vocab_size - 1
        # The wrapper must be in eval mode too: the exporter restores the wrapper's mode
        # recursively afterwards, which would leave the model's BatchNorms training.
        torch.onnx.export(TextEncoder(model).eval(), (ids,), str(out / "text.onnx"), dynamo=False, opset_version=OPSET,
                          input_names=["input_ids"], output_names=["text_embeds"],
                          dynamic_axes={"input_ids": {0: "n"}, "text_embeds": {0: "n"}})
    finally:
        torch.backends.mha.set_fastpath_enabled(True)
        model.eval()


def quantize_int8(out: Path) -> None:
    """vision.int8.onnx: ONNX Runtime dynamic (weight-only int8) quantisation of vision.onnx."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(out / "vision.onnx"), str(out / "vision.int8.onnx"), weight_type=QuantType.QInt8)


def convert_fp16(out: Path) -> None:
    """vision.fp16.onnx: vision.onnx with float16 weights and arithmetic (ONNX Runtime's
    converter), float32 inputs and outputs kept, so the server feeds and reads it unchanged.
    For GPUs; its accuracy against float32 is measured by `sea-serve eval`."""
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    half = convert_float_to_float16(onnx.load(str(out / "vision.onnx")), keep_io_types=True)
    onnx.save(half, str(out / "vision.fp16.onnx"))


def parity(model: SEA, out: Path, ids: np.ndarray, vision_file: str = "vision.onnx") -> dict[str, float]:
    """Max |ONNX Runtime - PyTorch| per output, on a random batch and the pair captions."""
    import onnxruntime as ort

    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 3, model.cfg.image_size, model.cfg.image_size, generator=g)
    with torch.no_grad():
        ref = [t.numpy() for t in model(x)] + [model.encode_text(torch.from_numpy(ids)).numpy()]
    vis = ort.InferenceSession(str(out / vision_file), providers=["CPUExecutionProvider"])
    txt = ort.InferenceSession(str(out / "text.onnx"), providers=["CPUExecutionProvider"])
    got = vis.run(None, {"image": x.numpy()}) + txt.run(None, {"input_ids": ids})
    names = ["action_logits", "object_logits", "patch_embeds", "text_embeds"]
    return {n: float(np.abs(a - b).max()) for n, a, b in zip(names, got, ref)}


def _tensor(name, dtype, shape):
    return {"name": name, "dtype": dtype, "shape": shape}


def write_manifest(out: Path, cfg, actions, objects, pairs, provenance: dict, extra_files: dict) -> dict:
    n = (cfg.image_size // cfg.model.dino["patch_size"]) ** 2
    d = provenance.pop("embed_dim")
    vision_io = dict(inputs=[_tensor("image", "float32", ["batch", 3, cfg.image_size, cfg.image_size])],
                     outputs=[_tensor("action_logits", "float32", ["batch", len(actions)]),
                              _tensor("object_logits", "float32", ["batch", len(objects)]),
                              _tensor("patch_embeds", "float32", ["batch", n, d])])
    files = {"vision": {"path": "vision.onnx", "sha256": sha256(out / "vision.onnx"), **vision_io},
             "text": {"path": "text.onnx", "sha256": sha256(out / "text.onnx"),
                      "inputs": [_tensor("input_ids", "int64", ["n", cfg.text.context_length])],
                      "outputs": [_tensor("text_embeds", "float32", ["n", d])]}}
    for key, path in extra_files.items():
        files[key] = {"path": path, "sha256": sha256(out / path), **vision_io}
    g = cfg.image_size // cfg.model.dino["patch_size"]
    manifest = {
        "format": "sea-bundle", "format_version": 1,
        "name": cfg.name, "version": provenance.pop("version"),
        "description": provenance.pop("description"),
        "provenance": provenance,
        "preprocess": {"width": cfg.image_size, "height": cfg.image_size, "resize": cfg.preprocess.resize,
                       "keep_aspect": False, "mean": cfg.preprocess.mean, "std": cfg.preprocess.std,
                       "channel_order": "RGB", "layout": "NCHW", "scale": 1 / 255},
        "grid": {"height": g, "width": g},
        "actions": [{"label": a, "phrase": world.phrase(a)} for a in actions],
        "objects": [{"label": o, "phrase": world.phrase(o)} for o in objects],
        "pairs": [list(p) for p in pairs],
        "captions": {"template": TEMPLATE, "alternates": ["I'm going to {action} the {object}", "I am about to {action} the {object}"]},
        "heatmap": {"beta": cfg.beta, "upsample": "bilinear_half_pixel"},
        "text": {"tokenizer": "tokenizer.json", "context_length": cfg.text.context_length},
        "files": files,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def write_golden(model: SEA, out: Path, data: Path, split: str, actions, objects, pairs, text_embeds: np.ndarray, count: int = 4) -> None:
    """golden/: images, preprocessed inputs and PyTorch outputs, for the server's tests."""
    gdir = out / "golden"
    if gdir.exists():
        shutil.rmtree(gdir)
    gdir.mkdir()
    cfg = model.cfg
    test = load_split(data, split).test
    chosen, seen_pairs = [], set()
    for s in test:  # the first image of each of the first `count` pairs (folder order)
        if (s.action, s.obj) not in seen_pairs:
            seen_pairs.add((s.action, s.obj))
            chosen.append(s)
        if len(chosen) == count:
            break
    pair_index = np.array([[actions.index(a), objects.index(o)] for a, o in pairs])
    grid = (cfg.image_size // cfg.model.dino["patch_size"],) * 2
    cases = []
    np.save(gdir / "text_embeds.npy", text_embeds.astype(np.float32))
    for i, s in enumerate(chosen):
        name = f"case{i}"
        shutil.copy(s.path, gdir / f"{name}{s.path.suffix}")
        from PIL import Image

        with Image.open(s.path) as im:
            width, height = im.size
        x = normalise(load_image(s.path, cfg.image_size)[None], cfg.preprocess.mean, cfg.preprocess.std)
        with torch.no_grad():
            la, lo, pe = (t.numpy()[0] for t in model(torch.from_numpy(x)))
        scores = predict.pair_scores(la, lo, pair_index)
        top = predict.top_k(scores, 5)
        heat = predict.heatmap(pe, text_embeds[top[0]], grid, width, height, cfg.beta)
        for key, arr in (("input", x), ("action_logits", la), ("object_logits", lo), ("patch_embeds", pe), ("heatmap_top1", heat)):
            np.save(gdir / f"{name}.{key}.npy", np.ascontiguousarray(arr, np.float32))
        cases.append({"name": name, "image": f"{name}{s.path.suffix}", "width": width, "height": height,
                      "label": [s.action, s.obj],
                      "top_k": [{"action": pairs[j][0], "object": pairs[j][1], "score": float(scores[j])} for j in top]})
    (gdir / "index.json").write_text(json.dumps({"beta": cfg.beta, "cases": cases}, indent=2) + "\n")


SAMPLES_DIR = "samples"
SAMPLE_COUNT = 4


def _parts(data: Path, split: str) -> dict[tuple[str, str], str]:
    """`<data>/<split>/parts.json` ({"format": "sea-parts/1", "pairs": {"action/object": part}}):
    the part each pair touches; empty when the data has none."""
    f = Path(data) / split / "parts.json"
    if not f.exists():
        return {}
    doc = json.loads(f.read_text())
    return {tuple(k.split("/", 1)): v for k, v in doc.get("pairs", {}).items()}


def pick_samples(test, pairs, parts: dict, count: int = SAMPLE_COUNT) -> list:
    """`count` test images for the web page, deterministically, one per object (distinct
    objects). Objects whose test images show two or more actions on different parts come
    first (where the explanation matters); among them, greedily, the object adding the most
    actions not covered by the objects already chosen, then the one with more parts, then
    by name. Each object's image is of its first action (sorted) not yet covered, the pair's
    first file by name. Only JPEGs of pairs the bundle lists."""
    known = set(map(tuple, pairs))
    by_pair: dict[tuple[str, str], list] = {}
    for s in test:
        if (s.action, s.obj) in known and s.path.suffix.lower() in (".jpg", ".jpeg"):
            by_pair.setdefault((s.action, s.obj), []).append(s)
    actions_of: dict[str, list[str]] = {}
    for a, o in sorted(by_pair):
        actions_of.setdefault(o, []).append(a)
    n_parts = {o: len({parts[(a, o)] for a in acts if (a, o) in parts}) for o, acts in actions_of.items()}
    chosen, covered = [], set()
    while len(chosen) < count and actions_of:
        def key(o):
            return (n_parts[o] < 2, -len(set(actions_of[o]) - covered), -n_parts[o], o)

        obj = min(actions_of, key=key)
        acts = actions_of.pop(obj)
        action = next((a for a in acts if a not in covered), acts[0])
        covered.update(acts)
        chosen.append(min(by_pair[(action, obj)], key=lambda s: s.path.name))
    return chosen


def write_samples(out: Path, data: Path, split: str, manifest: dict, count: int = SAMPLE_COUNT) -> list[dict]:
    """samples/: `count` egocentric test images of `data`'s `split` (see `pick_samples`), their
    JPEG bytes copied unchanged, each labelled with the pair it shows in the manifest's phrases
    ("cup (drink with)"); returns the manifest's `samples` entries. Replaces any samples/."""
    out = Path(out)
    act = {x["label"]: x["phrase"] for x in manifest["actions"]}
    obj = {x["label"]: x["phrase"] for x in manifest["objects"]}
    chosen = pick_samples(load_split(data, split).test, manifest["pairs"], _parts(data, split), count)
    sdir = out / SAMPLES_DIR
    if sdir.exists():
        shutil.rmtree(sdir)
    entries = []
    if not chosen:
        return entries
    sdir.mkdir()
    for s in chosen:
        size = s.path.stat().st_size
        if size > MAX_SAMPLE_BYTES:
            raise SystemExit(f"{s.path}: {size} bytes, over the {MAX_SAMPLE_BYTES} a sample may have")
        name = re.sub(r"[^A-Za-z0-9_-]+", "_", f"{s.obj}-{s.action}") + ".jpg"
        shutil.copyfile(s.path, sdir / name)
        entries.append({"file": f"{SAMPLES_DIR}/{name}",
                        "label": f"{obj.get(s.obj, world.phrase(s.obj))} ({act.get(s.action, world.phrase(s.action))})",
                        "action": s.action, "object": s.obj})
    return entries


def add_samples(bundle: Path, data: Path, split: str | None = None, count: int = SAMPLE_COUNT) -> list[dict]:
    """Writes samples/ into the bundle at `bundle` and lists them as the manifest's last key,
    `samples` (dropped when none fit); every other key keeps its bytes. `split`: the
    manifest's provenance split by default. Validates the bundle afterwards."""
    if not 0 <= count <= MAX_SAMPLES:
        raise SystemExit(f"{count} samples: a bundle has 0 to {MAX_SAMPLES}")
    bundle = Path(bundle)
    path = bundle / "manifest.json"
    text = path.read_text()
    manifest = json.loads(text)
    if json.dumps(manifest, indent=2) + "\n" != text:
        raise SystemExit(f"{path}: not in this exporter's layout (json.dumps, indent 2); "
                         "rewriting it would change more than its samples")
    manifest.pop("samples", None)
    entries = write_samples(bundle, data, split or manifest["provenance"].get("split", "Seen"), manifest, count)
    if entries:
        manifest["samples"] = entries
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    validate(bundle)
    return entries


def export(model: SEA, tok, out: Path, actions, objects, pairs, provenance: dict, golden_data: Path | None,
           golden_split: str, int8: bool, fp16: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    export_onnx(model, out)
    tokenizer.save(tok, out / "tokenizer.json")
    captions = [caption(a, o) for a, o in pairs]
    ids = np.asarray(tokenizer.encode(tok, captions), np.int64)
    with torch.no_grad():
        text_embeds = model.encode_text(torch.from_numpy(ids)).numpy()
    diffs = parity(model, out, ids)
    bad = {k: v for k, v in diffs.items() if v > PARITY_TOL}
    if bad:
        raise SystemExit(f"ONNX Runtime differs from PyTorch beyond {PARITY_TOL}: {bad}")
    extra = {}
    if int8:
        quantize_int8(out)
        extra["vision_int8"] = "vision.int8.onnx"
    if fp16:
        convert_fp16(out)
        extra["vision_fp16"] = "vision.fp16.onnx"
    provenance = dict(provenance, parity_max_abs_diff=diffs, embed_dim=int(text_embeds.shape[1]))
    write_manifest(out, cfg, actions, objects, pairs, provenance, extra)
    if golden_data:
        write_golden(model, out, golden_data, golden_split, actions, objects, pairs, text_embeds)
        add_samples(out, golden_data, golden_split)
    validate(out)
    return diffs


def provenance_metrics(item: str) -> dict:
    """One `MODEL=EVAL_JSON` argument as a provenance entry: the model the figures are of, the
    split and subset they were measured on, how many images, and the overall means."""
    model, sep, path = item.rpartition("=")
    if not sep or not model:
        raise SystemExit(f"--metrics {item}: expected MODEL=EVAL_JSON")
    r = json.loads(Path(path).read_text())
    return {"model": model, "split": r["split"], "subset": r.get("subset", "testset"), "images": r["images"],
            "metrics": r["overall"]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path)
    src.add_argument("--random-init", action="store_true", help="export the config's architecture untrained")
    src.add_argument("--samples-only", action="store_true",
                     help="only (re)write samples/ of the bundle at --out from --golden-data (no model needed)")
    p.add_argument("--config", default="base", help="with --random-init")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--golden-data", type=Path, help="AGD20K-layout data to pick golden images from")
    p.add_argument("--int8", action="store_true", help="also write vision.int8.onnx (dynamic quantisation)")
    p.add_argument("--fp16", action="store_true", help="also write vision.fp16.onnx (float16, for GPUs)")
    p.add_argument("--metrics", nargs="*", default=[], metavar="MODEL=EVAL_JSON",
                   help="figures to record in the provenance: which model they are of, and its eval JSON")
    p.add_argument("--version", default="0.1.0")
    p.add_argument("--samples", type=int, default=SAMPLE_COUNT, metavar="N", help="example images in samples/")
    p.add_argument("--split", help="with --samples-only: the data split (default: the manifest's provenance split)")
    a = p.parse_args(argv)
    if a.samples_only:
        if not a.golden_data:
            p.error("--samples-only needs --golden-data")
        entries = add_samples(a.out, a.golden_data, a.split, a.samples)
        print(f"{a.out}: {len(entries)} samples: " + "; ".join(f"{e['file']} \"{e['label']}\"" for e in entries))
        return
    if a.checkpoint:
        model, ck, tok = load_checkpoint(a.checkpoint)
        actions, objects, pairs = ck["actions"], ck["objects"], [tuple(x) for x in ck["pairs"]]
        data, split = ck["data"], ck["split"]
        synthetic = (Path(data) / "README.txt").exists() and "Synthetic" in (Path(data) / "README.txt").read_text()
        desc = (f"SEA network ({model.cfg.name}) trained on {'SYNTHETIC ' if synthetic else ''}AGD20K-layout data "
                f"({split} split). It demonstrates the pipeline; it does not recognise real-world objects." if synthetic
                else f"SEA network ({model.cfg.name}) trained on {data} ({split} split).")
    else:
        cfg = load_config(a.config)
        seed_everything(cfg.seed, cfg.train.threads)
        actions, objects = sorted(world.ACTIONS), sorted(world.OBJECT_NAMES)
        pairs = sorted(world.PAIRS)
        from types import SimpleNamespace

        split_like = SimpleNamespace(pairs=pairs, train_ego=[], test=[])
        tok = build_tokenizer(cfg, split_like)
        if cfg.text.tokenizer != "clip":
            cfg.text.vocab_size = tokenizer.vocab_size(tok)
            cfg.raw["text"]["vocab_size"] = cfg.text.vocab_size
        model = SEA(cfg, len(actions), len(objects)).eval()
        data, split, synthetic = "none (random initialisation)", "Seen", True
        desc = f"SEA {cfg.name} architecture with RANDOM weights, for parity and speed tests only."
    metrics = [provenance_metrics(item) for item in a.metrics]
    provenance = {"synthetic": synthetic, "data": data, "split": split, "config": model.cfg.raw, "commit": _git_commit(),
                  "created": dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat(), "metrics": metrics,
                  "version": a.version, "description": desc}
    diffs = export(model, tok, a.out, actions, objects, pairs, provenance, a.golden_data, split, a.int8, a.fp16)
    print(f"exported {a.out}; ONNX Runtime vs PyTorch max abs diff: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))


if __name__ == "__main__":
    main()
