"""The SEA network (Self-Explainable Affordance learning), after the paper's "SEA Model" section.

    image ─┬─ DINO-ViT  ─ F^D ─┐                 ┌─ f^D ─ Self-Explainable Former ─ f_cls ─┬─ action head
           └─ CLIP-ViT  ─ F^C ─┴─ Pixel-level ───┤                                          └─ object head
                                  Fusion Former  └─ f^C ─ patch embeddings (CLIP space)
    "I will cut with the knife" ─ CLIP text encoder ─ t ─ cos(t, f^C) ─ min-max ─ β ─ heatmap

Backbones are timm's VisionTransformer and open_clip's CLIP, so real weights (DINO, CLIP) load
by their usual names; the `tiny` config builds the same classes small and trains them from
scratch. The fused CLIP features are the CLIP patch tokens projected into CLIP's joint space
plus a zero-initialised correction from the fusion former, so with pretrained CLIP the map
starts out as CLIP's own patch-text similarity.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .config import Config


def _build_dino(cfg: Config) -> nn.Module:
    import timm
    from timm.models.vision_transformer import VisionTransformer

    d = cfg.model.dino
    if cfg.pretrained.dino:
        src = cfg.pretrained.dino
        kwargs = dict(pretrained=True, num_classes=0, img_size=cfg.image_size)
        if src.endswith((".pth", ".bin", ".safetensors", ".pt")):
            return timm.create_model(d["timm_name"], pretrained_cfg_overlay=dict(file=src), **kwargs)
        return timm.create_model(src, **kwargs)
    return VisionTransformer(img_size=cfg.image_size, patch_size=d["patch_size"], embed_dim=d["width"],
                             depth=d["layers"], num_heads=d["heads"], num_classes=0, dynamic_img_size=False)


def _build_clip(cfg: Config) -> nn.Module:
    import open_clip

    c = cfg.model.clip
    if c.get("open_clip_name"):
        pretrained = cfg.pretrained.clip or None
        openai = _openai_clip_state_dict(pretrained) if pretrained and Path(pretrained).is_file() else None
        if openai is not None:
            # OpenAI's CLIP uses QuickGELU; open_clip's "ViT-B-16" alone would silently use GELU.
            model = open_clip.create_model(c["open_clip_name"], pretrained=None, force_quick_gelu=True)
            model.load_state_dict(openai, strict=True)
        else:
            model = open_clip.create_model(c["open_clip_name"], pretrained=pretrained)
    else:
        vision = dict(image_size=cfg.image_size, patch_size=c["patch_size"], width=c["vision_width"],
                      layers=c["vision_layers"], head_width=c["vision_width"] // c["vision_heads"])
        text = dict(context_length=cfg.text.context_length, vocab_size=cfg.text.vocab_size,
                    width=c["text_width"], heads=c["text_heads"], layers=c["text_layers"])
        model = open_clip.CLIP(embed_dim=c["embed_dim"], vision_cfg=vision, text_cfg=text)
    model.visual.output_tokens = True
    return model


# Buffers that OpenAI's released CLIP files carry beside the weights (open_clip has none).
_OPENAI_CLIP_BUFFERS = ("input_resolution", "context_length", "vocab_size")


def _openai_clip_state_dict(path: str) -> dict | None:
    """The weights of a CLIP file in OpenAI's format — their release is a TorchScript archive
    (e.g. ViT-B-16.pt), or its state dict saved with `torch.save` — without OpenAI's extra
    buffers; None for any other file (open_clip loads those itself)."""
    import zipfile

    sd = None
    if zipfile.is_zipfile(path):
        try:
            sd = torch.jit.load(path, map_location="cpu").state_dict()
        except RuntimeError:
            sd = None  # a zip that is not TorchScript: torch.save's own format
    if sd is None:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:
            return None
    if not isinstance(sd, dict) or "input_resolution" not in sd:
        return None
    return {k: v for k, v in sd.items() if k not in _OPENAI_CLIP_BUFFERS}


def conv_stem(width: int, patch: int) -> nn.Sequential:
    """Stride-2 3x3 convolutions down to the patch grid: the "early convolutions" patch
    embedding (Xiao et al., 2021) that lets small ViTs train from scratch on little data.
    Used by `tiny` only (`model.conv_stem`); pretrained backbones keep their linear patchify."""
    layers, c, stride = [], 3, 1
    while stride < patch:
        out = max(16, width // (patch // stride // 2)) if stride * 2 < patch else width
        layers += [nn.Conv2d(c, out, 3, 2, 1), nn.BatchNorm2d(out), nn.GELU()] if stride * 2 < patch else [nn.Conv2d(c, out, 3, 2, 1)]
        c, stride = out, stride * 2
    return nn.Sequential(*layers)


class Block(nn.Module):
    """Pre-norm transformer block: attention (self or cross) then MLP, both residual."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, weights: bool = False):
        """The block's output; with `weights`, also the attention weights (mean over heads)."""
        q = self.norm_q(x)
        kv = q if context is None else self.norm_kv(context)
        a, w = self.attn(q, kv, kv, need_weights=weights)
        x = x + a
        x = x + self.mlp(self.norm_mlp(x))
        return (x, w) if weights else x


class PixelFusionFormer(nn.Module):
    """Parameter-shared transformer over both backbones' patch tokens of one image (PFF)."""

    def __init__(self, dino_dim: int, clip_dim: int, dim: int, heads: int, layers: int, grid: int):
        super().__init__()
        self.in_d = nn.Linear(dino_dim, dim)
        self.in_c = nn.Linear(clip_dim, dim)
        self.modality = nn.Parameter(torch.zeros(2, dim))
        self.pos = nn.Parameter(torch.randn(1, grid * grid, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, fd: torch.Tensor, fc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = fd.shape[1]
        x = torch.cat([self.in_d(fd) + self.modality[0] + self.pos, self.in_c(fc) + self.modality[1] + self.pos], 1)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x[:, :n], x[:, n:]


class SelfExplainableFormer(nn.Module):
    """MHSA within each view's DINO features, MHCA from a learned [CLS] token over all views, FFN."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.self_attn = Block(dim, heads)
        self.cls = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.cross = Block(dim, heads)
        self.norm = nn.LayerNorm(dim)

    def forward(self, views: list[torch.Tensor], attention: bool = False):
        """f_cls [B,dim]; with `attention`, also the [CLS] token's cross-attention over every
        view's tokens [B, ΣN] (mean over heads)."""
        tokens = torch.cat([self.self_attn(v) for v in views], 1)
        cls = self.cls.expand(tokens.shape[0], -1, -1)
        if attention:
            x, w = self.cross(cls, tokens, weights=True)
            return self.norm(x)[:, 0], w[:, 0]
        return self.norm(self.cross(cls, tokens))[:, 0]


@dataclass
class ViewFeatures:
    """What one image contributes: fused DINO tokens (for the SEF) and CLIP-space patch embeddings."""

    dino: torch.Tensor  # [B, N, dim]
    patches: torch.Tensor  # [B, N, D]
    local: torch.Tensor | None = None  # [B, N, C] the DINO patch embedding's output (local reach)


class SEA(nn.Module):
    """The full network; `forward` is the exported inference path (egocentric image only)."""

    def __init__(self, cfg: Config, n_actions: int, n_objects: int):
        super().__init__()
        self.cfg = cfg
        self.dino = _build_dino(cfg)
        self.clip = _build_clip(cfg)
        if getattr(cfg.model, "conv_stem", False):
            self.dino.patch_embed.proj = conv_stem(self.dino.embed_dim, cfg.model.dino["patch_size"])
            self.clip.visual.conv1 = conv_stem(self.clip.visual.conv1.out_channels, cfg.model.clip["patch_size"])
        dino_dim = self.dino.embed_dim
        clip_width = self.clip.visual.proj.shape[0]
        embed_dim = self.clip.visual.proj.shape[1]
        grid = cfg.image_size // cfg.model.dino["patch_size"]
        assert grid == cfg.image_size // cfg.model.clip["patch_size"], "DINO and CLIP grids must match"
        self.grid = grid
        m = cfg.model
        self.pff = PixelFusionFormer(dino_dim, clip_width, m.fusion_dim, m.fusion_heads, m.fusion_layers, grid)
        self.to_clip = nn.Linear(m.fusion_dim, embed_dim)
        nn.init.zeros_(self.to_clip.weight)
        nn.init.zeros_(self.to_clip.bias)
        self.sef = SelfExplainableFormer(m.fusion_dim, m.fusion_heads)
        self.action_head = nn.Linear(m.fusion_dim, n_actions)
        self.object_head = nn.Linear(m.fusion_dim, n_objects)
        # CLIP expects its own normalisation; inputs arrive normalised as the manifest says.
        mean_in, std_in = torch.tensor(cfg.preprocess.mean), torch.tensor(cfg.preprocess.std)
        mean_c, std_c = torch.tensor(cfg.model.clip["mean"]), torch.tensor(cfg.model.clip["std"])
        self.register_buffer("clip_scale", (std_in / std_c).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("clip_shift", ((mean_in - mean_c) / std_c).view(1, 3, 1, 1), persistent=False)
        if cfg.freeze_backbones:
            for p in list(self.dino.parameters()) + list(self.clip.parameters()):
                p.requires_grad_(False)

    def view(self, image: torch.Tensor) -> ViewFeatures:
        """Backbones + fusion for one batch of images."""
        d = self.dino
        local = d.patch_embed(image)  # timm's forward_features, step by step, to keep this output
        fd = d.norm(d.blocks(d.norm_pre(d.patch_drop(d._pos_embed(local)))))[:, d.num_prefix_tokens:]
        _, fc = self.clip.visual(image * self.clip_scale + self.clip_shift)
        gd, gc = self.pff(fd, fc)
        patches = fc @ self.clip.visual.proj + self.to_clip(gc)
        return ViewFeatures(gd, patches, local)

    def classify(self, views: list[ViewFeatures], attention: bool = False):
        """Action and object logits from the [CLS] token over the given views; with
        `attention`, also the [CLS] token's attention over their patches [B, ΣN]."""
        out = self.sef([v.dino for v in views], attention)
        f_cls, attn = out if attention else (out, None)
        logits = self.action_head(f_cls), self.object_head(f_cls)
        return (*logits, attn) if attention else logits

    def encode_text(self, input_ids: torch.Tensor) -> torch.Tensor:
        """CLIP text embeddings [N, D] (not normalised)."""
        return self.clip.encode_text(input_ids)

    def forward(self, image: torch.Tensor):
        """`image` [B,3,H,W] → action_logits [B,A], object_logits [B,O], patch_embeds [B,N,D]."""
        v = self.view(image)
        a, o = self.classify([v])
        return a, o, v.patches


class TextEncoder(nn.Module):
    """The exported text path: `input_ids` [N,L] → `text_embeds` [N,D]."""

    def __init__(self, sea: SEA):
        super().__init__()
        self.sea = sea

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.sea.encode_text(input_ids)


def patch_similarity(patches: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of each patch with one text embedding per row: [B,N,D] x [B,D] → [B,N]."""
    return torch.einsum("bnd,bd->bn", F.normalize(patches, dim=-1), F.normalize(text, dim=-1))


def minmax(x: torch.Tensor, dims=(-1,)) -> torch.Tensor:
    """Min-max normalisation over `dims` (the AGD20K protocol's 1e-10 epsilon)."""
    lo = x.amin(dim=dims, keepdim=True)
    hi = x.amax(dim=dims, keepdim=True)
    return (x - lo) / (hi - lo + 1e-10)
