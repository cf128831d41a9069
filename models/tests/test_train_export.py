"""A short training run on tiny synthetic data: the loss falls, export matches PyTorch."""

import json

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
    # Weak supervision learns slowly from 306 images: measured (deterministic) total loss
    # 9.55 → 8.60, action CE 3.67 → 2.98, object CE 3.75 → 3.70 over the first and last 4 steps.
    def mean(key, steps):
        return np.mean([x[key] for x in steps])

    assert mean("loss", h[-4:]) < 0.95 * mean("loss", h[:4]), h
    assert mean("action", h[-4:]) < 0.9 * mean("action", h[:4]), h

    _, ck, _ = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    out = tmp_path / "bundle"
    diffs = export_run(tmp_path / "run", out, small_data, "test", int8=True, fp16=True)
    assert all(v <= 1e-4 for v in diffs.values()), diffs
    index = json.loads((out / "golden" / "index.json").read_text())
    assert len(index["cases"]) == 4
    res = evaluate(Bundle(out), small_data, "Seen")
    # The smoke run learns: object accuracy above chance (measured T_o@1 0.097, int8 0.092,
    # after 6 epochs on this data; chance is 1/37 ≈ 0.027). (Actions are not in the
    # egocentric images, so their accuracy says little this early: T_a@1 0.174.)
    chance = 1 / len(ck["objects"])
    assert res["images"] > 0 and res["overall"]["T_o@1"] > 2 * chance, res["overall"]
    res8 = evaluate(Bundle(out, vision_file="vision.int8.onnx"), small_data, "Seen")
    assert res8["images"] == res["images"]
    print("int8", res8["overall"])
    assert res8["overall"]["T_o@1"] > 2 * chance, res8["overall"]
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
