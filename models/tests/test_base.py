"""The paper's `base` shapes: build, check tensor shapes, exercise the --pretrained loaders,
and export with ONNX Runtime parity (random init; real weights are not reachable here)."""

import numpy as np
import pytest
import torch

from sea import world
from sea.config import load_config
from sea.model import SEA

pytestmark = pytest.mark.heavy


def test_base_architecture_shapes():
    cfg = load_config("base")
    m = SEA(cfg, len(world.ACTIONS), len(world.OBJECT_NAMES)).eval()
    assert m.dino.embed_dim == 384 and len(m.dino.blocks) == 12
    assert m.clip.visual.proj.shape == (768, 512)
    with torch.no_grad():
        a, o, p = m(torch.randn(2, 3, 224, 224))
        t = m.encode_text(torch.zeros(3, 77, dtype=torch.long))
    assert a.shape == (2, len(world.ACTIONS)) and o.shape == (2, len(world.OBJECT_NAMES))
    assert p.shape == (2, 196, 512) and t.shape == (3, 512)
    assert not any(q.requires_grad for q in m.dino.parameters())  # frozen backbones


def test_pretrained_paths_load_weight_files(tmp_path):
    """Weights saved from the same architectures load back through --pretrained file paths."""
    import open_clip
    import timm

    dino = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0)
    torch.save(dino.state_dict(), tmp_path / "dino.pth")
    clip = open_clip.create_model("ViT-B-16", pretrained=None)
    torch.save(clip.state_dict(), tmp_path / "clip.bin")
    cfg = load_config("base", {"pretrained.dino": str(tmp_path / "dino.pth"), "pretrained.clip": str(tmp_path / "clip.bin")})
    m = SEA(cfg, 3, 4)
    assert torch.equal(m.dino.blocks[0].attn.qkv.weight, dino.blocks[0].attn.qkv.weight)
    assert torch.equal(m.clip.visual.proj, clip.visual.proj)


def test_base_exports_with_parity(tmp_path):
    from sea import export

    export.main(["--random-init", "--config", "base", "--out", str(tmp_path / "sea-base")])
    import json

    m = json.loads((tmp_path / "sea-base" / "manifest.json").read_text())
    diffs = m["provenance"]["parity_max_abs_diff"]
    assert all(v <= 1e-4 for v in diffs.values()), diffs
    assert m["text"]["context_length"] == 77
    assert np.isfinite(list(diffs.values())).all()
