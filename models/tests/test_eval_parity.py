"""`sea-serve eval` (Rust, through the serving engine) against `sea.eval` (Python, through
onnxruntime) on the same bundle and the same synthetic test split."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from PIL import Image

from sea import eval as sea_eval
from sea.bundle import Bundle

REPO = Path(__file__).resolve().parents[2]
BUNDLE = REPO / "models" / "sea-tiny"
KEYS = sea_eval.KEYS


def rust_eval(binary: Path, data: Path) -> dict:
    out = subprocess.run([str(binary), "eval", "--bundle", str(BUNDLE), "--data", str(data), "--split", "seen",
                          "--gt-intent", "--intent", "action", "--json"], cwd=REPO, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, f"sea-serve eval exited {out.returncode}; its stderr:\n{out.stderr}"
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def lossless_split(small_data, tmp_path_factory) -> Path:
    """The synthetic Seen test split with each image stored as a PNG at the model's input size
    (resized once, by PIL): both sides then decode and resize to identical pixels, so the
    comparison isolates everything after the decoder. GT maps, the oracle masks and
    `parts.json` are copied untouched."""
    size = Bundle(BUNDLE).manifest["preprocess"]["width"]
    src, dst = small_data / "Seen" / "testset", tmp_path_factory.mktemp("lossless") / "Seen" / "testset"
    for img in sorted((src / "egocentric").glob("*/*/*.jpg")):
        out = dst / img.relative_to(src).with_suffix(".png")
        out.parent.mkdir(parents=True, exist_ok=True)
        with Image.open(img) as im:
            im.convert("RGB").resize((size, size), Image.BILINEAR).save(out)
    shutil.copytree(src / "GT", dst / "GT")
    shutil.copytree(src / "masks", dst / "masks")
    shutil.copy(src.parent / "parts.json", dst.parent / "parts.json")
    return dst.parents[1]


def test_rust_and_python_agree_to_2e5(sea_serve_binary, lossless_split):
    """Both sides score maps in float64 from the cosine on; measured ≤ 7.5e-7 per image here
    (and on the full 802-image split), the rest being the model's float32 outputs."""
    py = sea_eval.evaluate(Bundle(BUNDLE), lossless_split, "Seen")
    rs = rust_eval(sea_serve_binary, lossless_split)
    assert rs["images"] == py["images"] == 207
    assert sorted(rs["overall"]) == sorted(py["overall"]) == sorted(KEYS)
    for k in KEYS:  # every key, the baselines, oracles and part discrimination included
        assert py["overall"][k] is not None and rs["overall"][k] is not None, k
        assert rs["overall"][k] == pytest.approx(py["overall"][k], abs=2e-5), k
    rows = {r["image"]: r for r in rs["rows"]}
    for p in py["rows"]:
        r = rows[p["image"]]
        assert (r["pred_action"], r["pred_object"]) == (p["pred_action"], p["pred_object"])
        for k in KEYS:
            assert (k in r) == (k in p), (p["image"], k)
            if k in p:
                assert r[k] == pytest.approx(p[k], abs=2e-5), (p["image"], k)
    for a, g in py["per_action"].items():
        for k in KEYS:
            assert (rs["per_action"][a][k] is None) == (g[k] is None), (a, k)
            if g[k] is not None:
                assert rs["per_action"][a][k] == pytest.approx(g[k], abs=2e-5), (a, k)


def test_jpeg_split_agrees_within_decoder_differences(sea_serve_binary, small_data):
    """On the JPEG originals both sides decode with libjpeg-turbo but resize differently
    (≤ 1 level; see docs/evaluation.md), so only the summary is compared, at the size of that
    effect: maps that do not depend on a ranking within the resize's effect; where a near-tie
    between two pairs flips (a few images), the figures that follow the ranking (top-1 maps,
    the GT action's best pair, T_*, part discrimination) may move by those images' share of
    the mean, times the most one image can move the figure."""
    py = sea_eval.evaluate(Bundle(BUNDLE), small_data, "Seen")
    rs = rust_eval(sea_serve_binary, small_data)
    rows = {r["image"]: r for r in rs["rows"]}
    assert rows.keys() == {p["image"] for p in py["rows"]}
    flips = [p["image"] for p in py["rows"]
             if (rows[p["image"]]["pred_action"], rows[p["image"]]["pred_object"]) != (p["pred_action"], p["pred_object"])]
    assert len(flips) <= 0.03 * len(rows), flips
    share = (len(flips) + 1) / len(rows)
    for k in KEYS:
        base = 0.02 if k.endswith("NSS") else 5e-3
        ranked = k.startswith(("top1_", "action_", "T_")) or k == "part_discrimination"
        span = 1.0 if k.startswith("T_") or k == "part_discrimination" else 5.0 if k.endswith(("KLD", "NSS")) else 1.0
        tol = base + share * span if ranked else base
        assert rs["overall"][k] == pytest.approx(py["overall"][k], abs=tol), (k, len(flips))
