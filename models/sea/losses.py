"""The paper's losses (formulas in models/README.md), plus the optional dense map loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def heatmap_weighted_embedding(heat: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
    """Hadamard product of heatmap [B,N] and features [B,N,D], mean-pooled → e [B,D]."""
    return (heat.unsqueeze(-1) * patches).mean(1)


def cosine_margin(e_exo: torch.Tensor, e_ego: torch.Tensor, alpha: float) -> torch.Tensor:
    """L_cos = max(0, 1 - α - cos(e_exo, e_ego)), batch mean."""
    return F.relu(1.0 - alpha - F.cosine_similarity(e_exo, e_ego, dim=-1)).mean()


def contrastive(visual: torch.Tensor, text: torch.Tensor, same: torch.Tensor, temperature: float, eps: float) -> torch.Tensor:
    """L_con = 1/n Σ_i Σ_j p_ij log(p_ij / (q_ij + ε)).

    p_ij: softmax over the batch's texts j of the cosine similarity of visual embedding i and
    text embedding j (divided by `temperature`); q_ij = 1 where sample j's (action, object)
    equals sample i's, else 0 (`same`, [n,n] bool).
    """
    sim = F.normalize(visual, dim=-1) @ F.normalize(text, dim=-1).T / temperature
    p = sim.softmax(-1)
    q = same.float()
    return (p * torch.log(p / (q + eps) + 1e-12)).sum(-1).mean()


def map_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Dense supervision on the patch grid (not in the paper; only when masks exist).

    `pred` is the min-max normalised cosine map [B,N]; `gt` the mask averaged onto the grid
    [B,N]. KLD as the field computes it (with a training-safe epsilon) plus an MSE term.
    """
    eps = 1e-6
    p = pred / (pred.sum(-1, keepdim=True) + eps)
    g = gt / (gt.sum(-1, keepdim=True) + eps)
    kld = (g * torch.log(g / (p + eps) + eps)).sum(-1).mean()
    g_max = gt / (gt.amax(-1, keepdim=True) + eps)
    return kld + F.mse_loss(pred, g_max)
