"""Inference-time postprocessing, the reference the Rust server is tested against.

- pair scores: p(action)·p(object) (softmax of each head), renormalised over valid pairs;
- heatmap: cosine(text embedding, patch embeddings) on the patch grid → bilinear upsampling
  (half-pixel centres, edge clamp: PyTorch's align_corners=False) to the image size →
  min-max normalisation (1e-10) → values below β set to 0.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def pair_scores(action_logits: np.ndarray, object_logits: np.ndarray, pair_index: np.ndarray) -> np.ndarray:
    """[A], [O], pair_index [P,2] (action idx, object idx) → [P] probabilities summing to 1."""
    pa, po = softmax(action_logits.astype(np.float64)), softmax(object_logits.astype(np.float64))
    s = pa[pair_index[:, 0]] * po[pair_index[:, 1]]
    return s / s.sum()


def top_k(scores: np.ndarray, k: int) -> list[int]:
    """Indices of the k best pairs, ties broken by the lower index."""
    return sorted(range(len(scores)), key=lambda i: (-scores[i], i))[:k]


def cosine_grid(patches: np.ndarray, text: np.ndarray, grid: tuple[int, int], dtype=np.float32) -> np.ndarray:
    """[N,D] patch embeddings, [D] text embedding → [gh,gw] cosine map, computed in `dtype`
    (float32 as served; float64 for the scored maps of `sea.eval`)."""
    patches, text = patches.astype(dtype), text.astype(dtype)
    p = patches / np.maximum(np.linalg.norm(patches, axis=-1, keepdims=True), 1e-12)
    t = text / max(np.linalg.norm(text), 1e-12)
    return (p @ t).reshape(grid).astype(dtype)


def upsample(grid_map: np.ndarray, width: int, height: int) -> np.ndarray:
    t = torch.from_numpy(np.ascontiguousarray(grid_map, np.float32))[None, None]
    return F.interpolate(t, size=(height, width), mode="bilinear", align_corners=False)[0, 0].numpy()


def heatmap(patches: np.ndarray, text: np.ndarray, grid: tuple[int, int], width: int, height: int, beta: float) -> np.ndarray:
    """The served heatmap [height,width] float32 in [0,1], zero below β."""
    m = upsample(cosine_grid(patches, text, grid), width, height).astype(np.float32)
    m = (m - m.min()) / (m.max() - m.min() + np.float32(1e-10))
    m[m < beta] = 0.0
    return m
