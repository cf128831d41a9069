"""The paper's `base` shapes: build, check tensor shapes, exercise the --pretrained loaders,
and export with ONNX Runtime parity (random init; real weights are not reachable here)."""

import numpy as np
import pytest
import torch
from torch import nn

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


def test_base_trains_exports_and_serves(small_data, tmp_path, sea_serve_binary):
    """The full-size path end to end: `base` (random init: no weights are reachable here)
    trained for two steps at 224 px, exported with ONNX Runtime parity, loaded as a bundle,
    and one request answered by the Rust server."""
    import json
    import urllib.request

    from conftest import Server, export_run
    from sea.bundle import Bundle
    from sea.train import train

    cfg = load_config("base", {"train.epochs": 1, "train.batch_size": 16})
    r = train(cfg, small_data, tmp_path / "run", limit_per_pair=1, log=lambda s: None, max_steps=2)
    assert len(r["history"]) == 2 and all(np.isfinite(h["loss"]) for h in r["history"]), r["history"]
    out = tmp_path / "bundle"
    diffs = export_run(tmp_path / "run", out, small_data, "base, two training steps (test)", int8=False)
    assert all(v <= 1e-4 for v in diffs.values()), diffs
    manifest = Bundle(out).manifest
    assert manifest["preprocess"]["width"] == 224 and manifest["text"]["context_length"] == 77

    with Server(sea_serve_binary, bundle=out, timeout=300) as server:
        image = next((small_data / "Seen" / "testset" / "egocentric").glob("*/*/*.jpg")).read_bytes()
        req = urllib.request.Request(f"http://{server.http}/v1/affordance?top_k=3", data=image,
                                     headers={"content-type": "image/jpeg"})
        answer = json.load(urllib.request.urlopen(req, timeout=60))
    assert answer["model"]["name"] == manifest["name"] and len(answer["predictions"]) == 3
    top = answer["predictions"][0]
    assert top["heatmap"]["encoding"] == "png" and top["heatmap"]["data"]
    assert (top["action"], top["object"]) in {(a["label"], o["label"]) for a in manifest["actions"] for o in manifest["objects"]}


def _dino_vits16_layout(seed: int) -> dict:
    """A state dict with the key layout and shapes of DINO's released ViT-S/16 backbone
    (`dino_deitsmall16_pretrain.pth`, facebookresearch/dino), written from that layout rather
    than from timm, with random values."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=g) * 0.02  # noqa: E731
    d, mlp = 384, 1536
    sd = {"cls_token": r(1, 1, d), "pos_embed": r(1, 197, d), "patch_embed.proj.weight": r(d, 3, 16, 16),
          "patch_embed.proj.bias": r(d), "norm.weight": 1 + r(d), "norm.bias": r(d)}
    for i in range(12):
        b = f"blocks.{i}."
        sd |= {b + "norm1.weight": 1 + r(d), b + "norm1.bias": r(d), b + "attn.qkv.weight": r(3 * d, d),
               b + "attn.qkv.bias": r(3 * d), b + "attn.proj.weight": r(d, d), b + "attn.proj.bias": r(d),
               b + "norm2.weight": 1 + r(d), b + "norm2.bias": r(d), b + "mlp.fc1.weight": r(mlp, d),
               b + "mlp.fc1.bias": r(mlp), b + "mlp.fc2.weight": r(d, mlp), b + "mlp.fc2.bias": r(d)}
    return sd


def _as_torchscript(sd: dict, path):
    """Saves `sd` as a TorchScript archive, the container of OpenAI's CLIP release."""
    root = nn.Module()
    for key, t in sd.items():
        *parts, name = key.split(".")
        mod = root
        for p in parts:
            if not hasattr(mod, p):
                mod.add_module(p, nn.Module())
            mod = getattr(mod, p)
        if t.dtype.is_floating_point:
            mod.register_parameter(name, nn.Parameter(t))
        else:
            mod.register_buffer(name, t)
    torch.jit.script(root).save(str(path))


def test_original_format_checkpoints_load_through_the_flags(tmp_path):
    """--pretrained-dino with DINO's original backbone file and --pretrained-clip with OpenAI's
    CLIP file (TorchScript archive or its state dict, QuickGELU) load every weight."""
    import open_clip

    dino = _dino_vits16_layout(1)
    torch.save(dino, tmp_path / "dino_deitsmall16_pretrain.pth")
    ref = open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True).state_dict()
    openai = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in ref.items()}
    openai |= {"input_resolution": torch.tensor(224), "context_length": torch.tensor(77),
               "vocab_size": torch.tensor(49408)}
    _as_torchscript(openai, tmp_path / "ViT-B-16.pt")
    torch.save(openai, tmp_path / "ViT-B-16-state-dict.pt")
    for clip_file in ("ViT-B-16.pt", "ViT-B-16-state-dict.pt"):
        from sea import train

        args = ["--config", "base", "--pretrained-dino", str(tmp_path / "dino_deitsmall16_pretrain.pth"),
                "--pretrained-clip", str(tmp_path / clip_file)]
        over = train.overrides(train.parser().parse_args([*args, "--data", "x", "--out", "y"]))
        m = SEA(load_config("base", over), 3, 4)
        for k, v in dino.items():
            assert torch.equal(m.dino.state_dict()[k], v), k
        got = m.clip.state_dict()
        for k, v in openai.items():
            if k not in ("input_resolution", "context_length", "vocab_size"):
                assert torch.equal(got[k], v), (clip_file, k)
        act = m.clip.transformer.resblocks[0].mlp.gelu
        assert type(act).__name__ == "QuickGELU", type(act)
