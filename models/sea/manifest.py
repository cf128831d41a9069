"""Bundle manifest: JSON Schema (`manifest.schema.json`) plus the checks a schema cannot express.

    python -m sea.manifest BUNDLE_DIR      # validate; exit 1 with every problem listed
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import jsonschema

SCHEMA = json.loads((Path(__file__).parent / "manifest.schema.json").read_text())
ONNX_DTYPES = {1: "float32", 7: "int64"}
# The server's bounds on `samples` (src/model/manifest.rs): entries, bytes per file.
MAX_SAMPLES = 16
MAX_SAMPLE_BYTES = 1 << 20
IMAGE_SIGNATURES = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n")


class BundleError(ValueError):
    """A bundle that cannot be served; the message names the file and every problem."""


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _onnx_signature(path: Path) -> dict[str, tuple[str, list]]:
    import onnx

    g = onnx.load(str(path), load_external_data=False).graph
    out = {}
    for v in list(g.input) + list(g.output):
        t = v.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in t.shape.dim]
        out[v.name] = (ONNX_DTYPES.get(t.elem_type, str(t.elem_type)), dims)
    return out


def problems(bundle: Path, manifest: dict) -> list[str]:
    """Everything wrong with `manifest` in `bundle` (empty when it can be served)."""
    errs = [f"manifest.json: {'/'.join(map(str, e.absolute_path)) or '(root)'}: {e.message}"
            for e in jsonschema.Draft202012Validator(SCHEMA).iter_errors(manifest)]
    if errs:
        return errs
    actions = [a["label"] for a in manifest["actions"]]
    objects = [o["label"] for o in manifest["objects"]]
    for kind, labels in (("actions", actions), ("objects", objects)):
        if len(set(labels)) != len(labels):
            errs.append(f"manifest.json: {kind}: duplicate labels")
    for i, (a, o) in enumerate(manifest["pairs"]):
        if a not in actions or o not in objects:
            errs.append(f"manifest.json: pairs/{i}: ({a}, {o}) not in the action/object vocabularies")
    if not (bundle / manifest["text"]["tokenizer"]).is_file():
        errs.append(f"{manifest['text']['tokenizer']}: missing")
    embeds = manifest["text"].get("caption_embeds")
    if "text" not in manifest["files"] and embeds is None:
        errs.append("manifest.json: files/text is missing (a bundle without a text encoder needs text/caption_embeds)")
    if embeds is not None and not (bundle / embeds).is_file():
        errs.append(f"{embeds}: missing (text/caption_embeds)")
    errs += _sample_problems(bundle, manifest, actions, objects)
    expect = {
        "vision": {"image": ("float32", None), "action_logits": ("float32", len(actions)),
                   "object_logits": ("float32", len(objects)), "patch_embeds": ("float32", None)},
        "text": {"input_ids": ("int64", manifest["text"]["context_length"]), "text_embeds": ("float32", None)},
    }
    for key, spec in manifest["files"].items():
        f = bundle / spec["path"]
        if not f.is_file():
            errs.append(f"{spec['path']}: missing (files/{key})")
            continue
        if "sha256" in spec and sha256(f) != spec["sha256"]:
            errs.append(f"{spec['path']}: sha256 does not match the manifest")
        try:
            sig = _onnx_signature(f)
        except Exception as e:  # noqa: BLE001 - any parse failure is a broken file
            errs.append(f"{spec['path']}: not a readable ONNX model ({e})")
            continue
        for t in spec["inputs"] + spec["outputs"]:
            if t["name"] not in sig:
                errs.append(f"{spec['path']}: no tensor named {t['name']!r} (has {sorted(sig)})")
                continue
            dtype, dims = sig[t["name"]]
            if dtype != t["dtype"]:
                errs.append(f"{spec['path']}: {t['name']} is {dtype}, manifest says {t['dtype']}")
            if len(dims) != len(t["shape"]) or any(isinstance(m, int) and isinstance(d, int) and d != m for d, m in zip(dims, t["shape"])):
                errs.append(f"{spec['path']}: {t['name']} has shape {dims}, manifest says {t['shape']}")
        kind = "vision" if key.startswith("vision") else key
        for name, (_, last) in expect.get(kind, {}).items():
            declared = {t["name"]: t for t in spec["inputs"] + spec["outputs"]}
            if name not in declared:
                errs.append(f"manifest.json: files/{key}: must declare tensor {name!r}")
            elif last is not None and declared[name]["shape"][-1] != last:
                errs.append(f"manifest.json: files/{key}: {name} last dimension {declared[name]['shape'][-1]} != {last}")
    return errs


def _sample_problems(bundle: Path, manifest: dict, actions: list[str], objects: list[str]) -> list[str]:
    """`samples`: each file inside the bundle (also after symbolic links), present, at most
    MAX_SAMPLE_BYTES, a JPEG, PNG or WebP image; its pair in the vocabularies."""
    errs = []
    root = Path(bundle).resolve()
    for i, s in enumerate(manifest.get("samples", [])):
        where = f"{s['file']} (samples/{i})"
        f = (root / s["file"]).resolve()
        if not f.is_relative_to(root):
            errs.append(f"{where}: outside the bundle")
            continue
        if not f.is_file():
            errs.append(f"{where}: missing")
            continue
        size = f.stat().st_size
        if size > MAX_SAMPLE_BYTES:
            errs.append(f"{where}: {size} bytes, at most {MAX_SAMPLE_BYTES}")
            continue
        head = f.read_bytes()[:12]
        if not (head.startswith(IMAGE_SIGNATURES) or (head[:4] == b"RIFF" and head[8:12] == b"WEBP")):
            errs.append(f"{where}: not a JPEG, PNG or WebP image")
        if "action" in s and s["action"] not in actions:
            errs.append(f"manifest.json: samples/{i}: action {s['action']!r} is not in the vocabulary")
        if "object" in s and s["object"] not in objects:
            errs.append(f"manifest.json: samples/{i}: object {s['object']!r} is not in the vocabulary")
    return errs


def validate(bundle: Path) -> dict:
    """The manifest of `bundle`, or BundleError listing every problem."""
    bundle = Path(bundle)
    path = bundle / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise BundleError(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise BundleError(f"{path}: not JSON ({e})") from None
    errs = problems(bundle, manifest)
    if errs:
        raise BundleError(f"{bundle}: invalid bundle:\n  " + "\n  ".join(errs))
    return manifest


def main(argv=None) -> int:
    args = argv if argv is not None else sys.argv[1:]
    if len(args) != 1:
        print("usage: python -m sea.manifest BUNDLE_DIR", file=sys.stderr)
        return 2
    try:
        m = validate(Path(args[0]))
    except BundleError as e:
        print(e, file=sys.stderr)
        return 1
    print(f"{args[0]}: valid {m['format']} v{m['format_version']} ({m['name']} {m['version']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
