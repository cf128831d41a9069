"""A short training run on tiny synthetic data: the loss falls, export matches PyTorch."""

import json
import shutil
from pathlib import Path

import numpy as np

from conftest import export_run
from sea.config import load_config
from sea.eval import evaluate
from sea.bundle import Bundle
from sea.train import load_checkpoint, train


def test_training_smoke_run_loss_falls_and_export_is_exact(small_data, tmp_path):
    cfg = load_config("tiny", {"train.epochs": 6, "train.batch_size": 16, "train.warmup_steps": 5})
    r = train(cfg, small_data, tmp_path / "run", log=lambda s: None)
    h = r["history"]
    # Weak supervision learns slowly from 306 images: measured (deterministic) over the first
    # and last 4 steps, action CE 3.68 → 3.25, object 3.74 → 3.32, exocentric CAM 4.77 → 4.53,
    # egocentric CAM 3.57 → 3.31. (The total is no guide: the prototype loss, weight 3,
    # joins after the first epoch: 15.91 → 15.75.)
    def mean(key, steps):
        return np.mean([x[key] for x in steps])

    ce = lambda steps: sum(mean(k, steps) for k in ("action", "object", "exo_cam", "ego_cam"))  # noqa: E731
    assert ce(h[-4:]) < 0.95 * ce(h[:4]), h
    assert mean("action", h[-4:]) < 0.92 * mean("action", h[:4]), h
    assert mean("cos", h[-4:]) > 0, "the prototype loss never joined"

    _, ck, _ = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    out = tmp_path / "bundle"
    diffs = export_run(tmp_path / "run", out, small_data, "test", int8=True, fp16=True)
    assert all(v <= 1e-4 for v in diffs.values()), diffs
    index = json.loads((out / "golden" / "index.json").read_text())
    assert len(index["cases"]) == 4
    samples = json.loads((out / "manifest.json").read_text())["samples"]  # for the web page
    assert len(samples) == 4 and all((out / s["file"]).is_file() for s in samples)
    res = evaluate(Bundle(out), small_data, "Seen")
    # The smoke run learns: object accuracy above chance (measured T_o@1 0.058, int8 0.053,
    # after 6 epochs on this data; chance is 1/37 ≈ 0.027). (Actions are not in the
    # egocentric images, so their accuracy says little this early: T_a@1 0.174.)
    chance = 1 / len(ck["objects"])
    assert res["images"] > 0 and res["overall"]["T_o@1"] > 1.5 * chance, res["overall"]
    res8 = evaluate(Bundle(out, vision_file="vision.int8.onnx"), small_data, "Seen")
    assert res8["images"] == res["images"]
    print("int8", res8["overall"])
    assert res8["overall"]["T_o@1"] > 1.5 * chance, res8["overall"]
    # float16 (for GPUs): the same answers up to float16 rounding.
    res16 = evaluate(Bundle(out, vision_file="vision.fp16.onnx"), small_data, "Seen")
    assert res16["images"] == res["images"]
    print("fp16", res16["overall"])
    for key in ("T_o@1", "T_a@1"):
        assert abs(res16["overall"][key] - res["overall"][key]) <= 0.02, (key, res16["overall"], res["overall"])
    assert abs(res16["overall"]["top1_KLD"] - res["overall"]["top1_KLD"]) <= 0.01, (res16["overall"], res["overall"])


def test_training_is_deterministic(small_data, tmp_path):
    cfg = lambda: load_config("tiny", {"train.epochs": 1, "train.batch_size": 16})  # noqa: E731
    a = train(cfg(), small_data, tmp_path / "a", log=lambda s: None)["history"]
    b = train(cfg(), small_data, tmp_path / "b", log=lambda s: None)["history"]
    assert [x["loss"] for x in a] == [x["loss"] for x in b]


def test_exo_per_ego_feeds_k_exocentric_images_per_egocentric_one(small_data, tmp_path, monkeypatch):
    from sea.model import SEA

    sizes = []
    view = SEA.view
    monkeypatch.setattr(SEA, "view", lambda self, image: sizes.append(len(image)) or view(self, image))
    cfg = load_config("tiny", {"train.epochs": 1, "train.batch_size": 16, "train.exo_per_ego": 3})
    h = train(cfg, small_data, tmp_path / "k3", log=lambda s: None)["history"]
    assert all(np.isfinite(x["loss"]) and x["cos"] >= 0 for x in h)
    # Each step: one egocentric batch, then 3× as many exocentric images.
    ego, exo = sizes[0::2], sizes[1::2]
    assert len(ego) == len(h) and [3 * e for e in ego] == exo, sizes


def test_weak_configs_read_no_mask_and_no_point_label(small_data, tmp_path, monkeypatch):
    """Weak supervision means image-level labels only: a weak training run opens training
    images and nothing else (no `trainset/GT` masks, no test or validation file); the dense
    variant, which is labelled, does open the masks (so the spy sees what it should)."""
    from PIL import Image

    from sea import dataset
    from sea.common import build_tokenizer
    from sea.train import Prepared

    opened = []
    real_open = Image.open
    monkeypatch.setattr(Image, "open", lambda fp, *a, **k: opened.append(str(fp)) or real_open(fp, *a, **k))
    labelled = lambda: [p for p in opened if "/GT/" in p or "/masks/" in p or "/testset/" in p or "/valset/" in p]  # noqa: E731
    for name in ("tiny", "base"):
        cfg = load_config(name)
        assert cfg.loss.recipe == "locate" and cfg.loss.weights.map == 0, name
        split = dataset.load_split(small_data, "Seen")
        Prepared(split, cfg, build_tokenizer(cfg, split))
        assert opened and not labelled(), (name, labelled()[:3])
    train(load_config("tiny", {"train.batch_size": 16}), small_data, tmp_path / "weak", log=lambda s: None, max_steps=2)
    assert not labelled(), labelled()[:3]
    dense = load_config("tiny", {"loss.recipe": "paper", "loss.weights.map": 1.0, "train.exo_per_ego": 1})
    split = dataset.load_split(small_data, "Seen")
    Prepared(split, dense, build_tokenizer(dense, split))
    assert any("/trainset/GT/" in p for p in labelled())


def test_samples_only_gives_a_bundle_examples_and_keeps_the_rest_of_its_manifest(small_data, bundle_copy):
    from sea import export as ex
    from sea.manifest import validate

    path = bundle_copy / "manifest.json"
    m = json.loads(path.read_text())
    m.pop("samples", None)
    without = json.dumps(m, indent=2) + "\n"
    path.write_text(without)
    shutil.rmtree(bundle_copy / "samples", ignore_errors=True)

    ex.main(["--samples-only", "--out", str(bundle_copy), "--golden-data", str(small_data)])
    text = path.read_text()
    got = validate(bundle_copy)
    # Every other key byte for byte; `samples` appended last.
    assert text.startswith(without[:-3]) and text[len(without) - 3:].startswith(',\n  "samples": ['), text[-400:]
    assert list(got) == list(m) + ["samples"]
    samples = got["samples"]
    assert len(samples) == ex.SAMPLE_COUNT
    assert len({s["object"] for s in samples}) == len(samples)
    parts = ex._parts(small_data, "Seen")
    for s in samples:
        a, o = s["action"], s["object"]
        assert [a, o] in got["pairs"]
        assert s["label"] == f"{o.replace('_', ' ')} ({a.replace('_', ' ')})"
        # The test image's bytes, unchanged.
        folder = small_data / "Seen" / "testset" / "egocentric" / a / o
        data = (bundle_copy / s["file"]).read_bytes()
        assert any(f.read_bytes() == data for f in folder.glob("*.jpg")), s
        # Objects with actions on different parts come first (the data has enough of them).
        if parts:
            assert len({p for (pa, po), p in parts.items() if po == o}) >= 2, s
    # Deterministic: a second run writes the same.
    files = {f.name: f.read_bytes() for f in (bundle_copy / "samples").iterdir()}
    ex.main(["--samples-only", "--out", str(bundle_copy), "--golden-data", str(small_data)])
    assert path.read_text() == text
    assert {f.name: f.read_bytes() for f in (bundle_copy / "samples").iterdir()} == files


def test_pick_samples_prefers_objects_with_actions_on_different_parts():
    from types import SimpleNamespace

    from sea.export import pick_samples

    def img(a, o, name="0001.jpg"):
        return SimpleNamespace(action=a, obj=o, path=Path(f"/d/{a}/{o}/{name}"))

    test = [img("hold", "apple"), img("eat", "apple"),  # one part for both actions
            img("hold", "cup", "b.jpg"), img("hold", "cup", "a.jpg"), img("drink_with", "cup"),
            img("hold", "knife"), img("cut_with", "knife"), img("hold", "ghost"),
            img("open", "book", "x.png")]  # not a JPEG
    pairs = [["hold", "apple"], ["eat", "apple"], ["hold", "cup"], ["drink_with", "cup"], ["hold", "knife"],
             ["cut_with", "knife"], ["open", "book"]]  # ("hold", "ghost") is not the bundle's
    parts = {("hold", "apple"): "body", ("eat", "apple"): "body", ("hold", "cup"): "handle",
             ("drink_with", "cup"): "rim", ("hold", "knife"): "handle", ("cut_with", "knife"): "blade"}
    chosen = pick_samples(test, pairs, parts, count=3)
    # cup and knife (two parts each) before apple; cup first by name; knife's first action
    # not shown yet; the first file by name.
    assert [(s.obj, s.action, s.path.name) for s in chosen] == [
        ("cup", "drink_with", "0001.jpg"), ("knife", "cut_with", "0001.jpg"), ("apple", "eat", "0001.jpg")]
    assert pick_samples(test, pairs, parts, count=10)[-1].obj == "apple"
