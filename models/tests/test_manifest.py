"""The bundle validator accepts the shipped bundle and names the problem in a broken one."""

import json

import pytest

from sea.manifest import BundleError, validate


def _edit(bundle, fn):
    path = bundle / "manifest.json"
    m = json.loads(path.read_text())
    fn(m)
    path.write_text(json.dumps(m))


def test_shipped_bundle_is_valid(bundle_copy):
    m = validate(bundle_copy)
    assert m["name"] == "sea-tiny" and m["provenance"]["synthetic"] is True


@pytest.mark.parametrize("mutate, message", [
    (lambda m: m.update(format_version=2), "format_version"),
    (lambda m: m["heatmap"].update(beta=1.5), "beta"),
    (lambda m: m["pairs"].append(["juggle", "knife"]), "pairs/"),
    (lambda m: m["files"]["vision"]["outputs"][0].update(name="logits"), "no tensor named 'logits'"),
    (lambda m: m["files"]["vision"]["outputs"][0]["shape"].__setitem__(1, 3), "action_logits"),
    (lambda m: m["files"]["text"]["inputs"][0].update(dtype="float32"), "input_ids is int64"),
    (lambda m: m["files"]["vision"].update(path="missing.onnx"), "missing.onnx: missing"),
    (lambda m: m.pop("grid"), "'grid' is a required property"),
])
def test_broken_manifest_is_rejected_with_a_clear_message(bundle_copy, mutate, message):
    _edit(bundle_copy, mutate)
    with pytest.raises(BundleError, match=None) as e:
        validate(bundle_copy)
    assert message in str(e.value), str(e.value)


def test_corrupt_onnx_and_checksum(bundle_copy):
    (bundle_copy / "text.onnx").write_bytes(b"not onnx")
    with pytest.raises(BundleError) as e:
        validate(bundle_copy)
    assert "text.onnx: sha256 does not match" in str(e.value)


def test_strip_text_keeps_the_captions_embeddings(bundle_copy, tmp_path):
    import numpy as np

    from sea.bundle import Bundle, strip_text

    full = Bundle(bundle_copy)
    out = strip_text(bundle_copy, tmp_path / "no-text")
    assert not (out / "text.onnx").exists()
    m = validate(out)
    assert "text" not in m["files"] and m["text"]["caption_embeds"] == "caption_embeds.f32"
    stripped = Bundle(out)
    assert stripped.text is None
    np.testing.assert_array_equal(stripped.text_embeds, full.text_embeds.astype(np.float32))
    with pytest.raises(ValueError, match="no text encoder"):
        stripped.embed_texts(["I will hold the cup"])


def test_shipped_bundle_lists_its_samples(bundle_copy):
    m = validate(bundle_copy)
    assert 1 <= len(m["samples"]) <= 16
    assert len({s["object"] for s in m["samples"]}) == len(m["samples"])
    for s in m["samples"]:
        assert s["file"].startswith("samples/") and (bundle_copy / s["file"]).read_bytes()[:3] == b"\xff\xd8\xff"
        assert s["label"] and [s["action"], s["object"]] in m["pairs"]


@pytest.mark.parametrize("mutate, message", [
    (lambda m: m["samples"][0].update(file="../manifest.json"), "samples/0/file"),
    (lambda m: m["samples"][0].update(file="/etc/passwd"), "samples/0/file"),
    (lambda m: m["samples"][0].update(file="samples/./x.jpg"), "samples/0/file"),
    (lambda m: m["samples"][0].update(file="samples/none.jpg"), "samples/none.jpg (samples/0): missing"),
    (lambda m: m["samples"][0].update(file="tokenizer.json"), "not a JPEG, PNG or WebP image"),
    (lambda m: m["samples"][0].update(object="unicorn"), "object 'unicorn' is not in the vocabulary"),
    (lambda m: m["samples"][0].update(label=""), "samples/0/label"),
    (lambda m: m["samples"][0].pop("label"), "'label' is a required property"),
    (lambda m: m.update(samples=m["samples"] * 5), "samples: "),
])
def test_broken_samples_are_rejected(bundle_copy, mutate, message):
    _edit(bundle_copy, mutate)
    with pytest.raises(BundleError) as e:
        validate(bundle_copy)
    assert message in str(e.value), str(e.value)


def test_samples_that_escape_or_are_too_large_are_rejected(bundle_copy, tmp_path):
    outside = tmp_path / "outside.jpg"
    first = json.loads((bundle_copy / "manifest.json").read_text())["samples"][0]["file"]
    outside.write_bytes((bundle_copy / first).read_bytes())
    (bundle_copy / "samples" / "link.jpg").symlink_to(outside)
    _edit(bundle_copy, lambda m: m["samples"][0].update(file="samples/link.jpg"))
    with pytest.raises(BundleError, match=r"samples/link.jpg \(samples/0\): outside the bundle"):
        validate(bundle_copy)
    _edit(bundle_copy, lambda m: m["samples"][0].update(file=first))
    (bundle_copy / first).write_bytes(b"\xff\xd8\xff" + bytes(1 << 20))
    with pytest.raises(BundleError, match="1048579 bytes, at most 1048576"):
        validate(bundle_copy)
