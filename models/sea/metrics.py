"""Heatmap and caption metrics, exactly as `docs/evaluation.md` defines them (the field's
protocol).

Maps are compared at 224x224. A constant prediction (std 0) has no defined NSS: we score it
0 (its z-scores are taken as 0); `kld` and `sim` see a positive constant map as uniform (the
`uniform` baseline is one, passed to them directly). A model's map is min-max scaled first
(`to_eval_map`), which turns a constant one into zeros (SIM 0, the worst KLD): a model that
says nothing scores worse than the uniform baseline, not the same.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

EPS = 1e-12
SIZE = 224


def to_eval_map(grid: np.ndarray, size: int = SIZE) -> np.ndarray:
    """[g,g] patch map → bilinear (half-pixel) to size x size → min-max (1e-10), in float64."""
    t = torch.from_numpy(np.ascontiguousarray(grid, np.float64))[None, None]
    m = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False)[0, 0].numpy()
    return (m - m.min()) / (m.max() - m.min() + 1e-10)


def kld(pred: np.ndarray, gt: np.ndarray) -> float:
    p = pred / (pred.sum() + EPS)
    g = gt / (gt.sum() + EPS)
    return float((g * np.log(g / (p + EPS) + EPS)).sum())


def sim(pred: np.ndarray, gt: np.ndarray) -> float:
    p = pred / (pred.sum() + EPS)
    g = gt / (gt.sum() + EPS)
    return float(np.minimum(p, g).sum())


def nss(pred: np.ndarray, gt: np.ndarray) -> float:
    std = pred.std()
    s = (pred - pred.mean()) / std if std > 0 else np.zeros_like(pred)
    f = (gt - gt.min()) / (gt.max() - gt.min() + EPS)
    fix = (f > 0.1).astype(np.float64)
    return float((s * fix).sum() / (fix + EPS).sum())


def heatmap_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    pred = pred.astype(np.float64)
    gt = gt.astype(np.float64)
    return {"KLD": kld(pred, gt), "SIM": sim(pred, gt), "NSS": nss(pred, gt)}


def centre_gaussian(size: int = SIZE, sigma_frac: float = 0.25) -> np.ndarray:
    """The centre-bias baseline map: an isotropic Gaussian at the centre, σ = sigma_frac · size."""
    c = (np.arange(size) + 0.5) - size / 2
    g = np.exp(-(c[None, :] ** 2 + c[:, None] ** 2) / (2 * (sigma_frac * size) ** 2))
    return (g - g.min()) / (g.max() - g.min() + 1e-10)


def uniform(size: int = SIZE) -> np.ndarray:
    """The chance baseline: a constant map (every pixel equally likely)."""
    return np.ones((size, size))


def win(own: float, other: float) -> float:
    """One part-discrimination comparison of two KLDs: 1 if `own` is lower, 0.5 on a tie."""
    return 1.0 if own < other else 0.5 if own == other else 0.0


def topk_hit(ranked: list, truth, k: int) -> float:
    return float(truth in ranked[:k])
