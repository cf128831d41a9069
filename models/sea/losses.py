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


# --- LOCATE's weak supervision (Li et al., CVPR 2023), as the `locate` recipe uses it ---------
# The paper's L_cos is LOCATE's part-prototype loss; these are the parts its prose leaves out:
# a CAM whose classifier is the caption's text embedding, a part prototype clustered from the
# exocentric CAM region, descriptors the loss cannot move, and a concentration term.


def cam(patches: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """Class activation maps whose classifier is the text: cos(patch, text) [B,N] x [P,D] → [B,N,P]."""
    return F.normalize(patches, dim=-1) @ F.normalize(text, dim=-1).T


def cam_logits(maps: torch.Tensor, scale: float, top: float) -> torch.Tensor:
    """Image-level logits [B,P] from CAMs [B,N,P]: `scale` times the mean of each map's top
    `top` fraction of patches (top-k pooling: evidence may be local, as an action's is)."""
    k = max(1, round(top * maps.shape[1]))
    return scale * maps.topk(k, dim=1).values.mean(1)


def group_logits(pair_logits: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """Logits of groups of pairs (e.g. objects) [B,G]: log-sum-exp over each group's pairs;
    `groups` [G,P] bool."""
    x = pair_logits[:, None, :].masked_fill(~groups[None], float("-inf"))
    return x.logsumexp(-1)


def kmeans(x: torch.Tensor, valid: torch.Tensor, first: torch.Tensor, k: int, iters: int = 8) -> torch.Tensor:
    """Deterministic k-means of each row's valid points, batched: x [B,M,C], valid [B,M] bool,
    first [B] (the index of each row's first centroid: its strongest point) → centroids
    [B,k,C]. Farthest-point initialisation, then Lloyd iterations; a cluster left empty keeps
    its centroid."""
    rows = torch.arange(len(x))
    sq = (x * x).sum(-1)  # [B,M]
    dist = lambda c: sq[..., None] - 2 * x @ c.transpose(1, 2) + (c * c).sum(-1)[:, None]  # noqa: E731  [B,M,k']
    c = x[rows, first][:, None]
    for _ in range(1, k):
        far = dist(c).amin(-1).masked_fill(~valid, float("-inf")).argmax(-1)
        c = torch.cat([c, x[rows, far][:, None]], 1)
    for _ in range(iters):
        onehot = F.one_hot(dist(c).argmin(-1), k).to(x.dtype) * valid[..., None]  # [B,M,k]
        count = onehot.sum(1)[..., None]  # [B,k,1]
        c = torch.where(count > 0, onehot.transpose(1, 2) @ x / count.clamp_min(1), c)
    return c


def part_score(centroids: torch.Tensor, ego_desc: torch.Tensor, saliency: torch.Tensor) -> torch.Tensor:
    """How well each centroid's similarity map on the egocentric image falls on its salient
    region (LOCATE's part selection), batched: [B,k,C], [B,N,C], [B,N] → [B,k]. Both maps are
    binarised at their mean; the score averages the share of the centroid's region inside the
    salient one and the salient region's share of their union. A hand cluster (there is no
    hand in egocentric images) and a background cluster score low; the touched part's high."""
    sim = F.normalize(centroids, dim=-1) @ F.normalize(ego_desc, dim=-1).transpose(1, 2)  # [B,k,N]
    lo, hi = sim.amin(-1, keepdim=True), sim.amax(-1, keepdim=True)
    sim = (sim - lo) / (hi - lo + 1e-12)
    hard = (sim > sim.mean(-1, keepdim=True)).float()
    sal = (saliency > saliency.mean(-1, keepdim=True)).float()[:, None]  # [B,1,N]
    inter = (hard * sal).sum(-1)
    union = hard.sum(-1) + sal.sum(-1) - inter
    return (inter / hard.sum(-1).clamp_min(1) + sal.sum(-1) / union.clamp_min(1)) / 2


def evidence_score(centroids: torch.Tensor, points: torch.Tensor, valid: torch.Tensor, cam: torch.Tensor,
                   ego_desc: torch.Tensor) -> torch.Tensor:
    """Each cluster's share of the pair's exocentric evidence, batched: the mean CAM of its
    member points ([B,k,C], [B,M,C], [B,M] bool, [B,M], [B,N,C] → [B,k]), except the cluster
    the egocentric image lacks most (the lowest best cosine to any of its patches: the hand,
    which no egocentric image shows), which scores -1. The cluster kept is then the one the
    pair's CAM finds most telling beside the hand — the touched part — rather than the one
    that covers most of the object (`part_score`)."""
    k = centroids.shape[1]
    dist = ((points[:, :, None] - centroids[:, None]) ** 2).sum(-1)  # [B,M,k]
    member = F.one_hot(dist.argmin(-1), k).to(cam) * valid[..., None]
    mean_cam = (member * cam[..., None]).sum(1) / member.sum(1).clamp_min(1)
    presence = (F.normalize(centroids, dim=-1) @ F.normalize(ego_desc, dim=-1).transpose(1, 2)).amax(-1)
    return mean_cam.masked_fill(F.one_hot(presence.argmin(-1), k).bool(), -1.0)


def pooled(heat: torch.Tensor, desc: torch.Tensor) -> torch.Tensor:
    """The heatmap-weighted mean of descriptors: Σ h·f / Σ h, [B,N] x [B,N,C] → [B,C]."""
    return (heat.unsqueeze(-1) * desc).sum(1) / (heat.sum(1, keepdim=True) + 1e-6)


def prototype_hinge(embedding: torch.Tensor, prototype: torch.Tensor, margin: float) -> torch.Tensor:
    """max(0, 1 - cos(e_ego, prototype) - margin), batch mean (LOCATE's part-prototype loss)."""
    return F.relu(1.0 - F.cosine_similarity(embedding, prototype, dim=-1) - margin).mean()


def concentration(heat: torch.Tensor, grid: int) -> torch.Tensor:
    """Spatial variance of each map about its centroid (in units of the image side), batch mean:
    small when the map is one compact blob (LOCATE's concentration loss)."""
    ys, xs = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    pos = torch.stack([xs.flatten(), ys.flatten()], -1).float().to(heat) / grid  # [N,2]
    w = heat / (heat.sum(1, keepdim=True) + 1e-6)
    centre = w @ pos  # [B,2]
    return (w * ((pos[None] - centre[:, None]) ** 2).sum(-1)).sum(1).mean()


def pair_contrast(maps: torch.Tensor, desc: torch.Tensor, bank: torch.Tensor, groups: torch.Tensor,
                  temperature: float) -> torch.Tensor:
    """Tells an object's actions apart on its egocentric image: the map of each of the object's
    pairs q ([B,N,P] min-max maps, [B,N,C] descriptors) pools descriptors that should be
    nearer q's running part prototype (`bank` [P,C], zero rows unseen) than any other of the
    object's pairs' (`groups` [B,P] bool): cross-entropy over the object's seen pairs of the
    cosines / `temperature`, for every image and each of its object's seen pairs."""
    seen = bank.norm(dim=-1) > 0  # [P]
    mask = groups & seen[None]  # [B,P]: the object's pairs with a prototype
    e = torch.einsum("bnp,bnc->bpc", maps, desc) / (maps.sum(1)[..., None] + 1e-6)  # [B,P,C]
    logits = F.normalize(e, dim=-1) @ F.normalize(bank, dim=-1).T / temperature  # [B,P(map),P(proto)]
    logits = logits.masked_fill(~mask[:, None, :], float("-inf"))
    rows = mask & (mask.sum(-1, keepdim=True) >= 2)  # [B,P]: maps with a rival to tell apart from
    if not rows.any():
        return torch.zeros(())
    b, q = rows.nonzero(as_tuple=True)
    return F.cross_entropy(logits[b, q], q)
