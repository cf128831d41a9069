"""The ablation switches' losses (models/README.md, "Telling an object's actions apart")."""

import torch

from sea import losses


def test_evidence_score_drops_the_cluster_the_egocentric_image_lacks_and_keeps_the_telling_one():
    e = torch.eye(4)
    centroids = e[[0, 1, 2]][None]  # hand, part, rest
    points = e[[0, 0, 1, 1, 2, 2]][None]
    valid = torch.ones(1, 6, dtype=torch.bool)
    cam = torch.tensor([[1.0, 1.0, 0.8, 0.8, 0.3, 0.3]])  # the hand is the most telling, then the part
    ego = e[[1, 2, 2, 3]][None]  # no hand in the egocentric image
    score = losses.evidence_score(centroids, points, valid, cam, ego)
    assert score[0, 0] == -1 and score.argmax() == 1
    assert torch.allclose(score[0, 1:], torch.tensor([0.8, 0.3]))


def test_pair_contrast_is_low_when_each_map_pools_its_own_pairs_prototype():
    e = torch.eye(4)
    desc = e[[0, 1, 2, 3]][None]  # four patches, one descriptor each
    bank = torch.stack([e[0], e[1], torch.zeros(4)])  # pair 2 has no prototype yet
    groups = torch.tensor([[True, True, True]])
    own = torch.tensor([[[1.0, 0, 1], [0, 1, 1], [0, 0, 1], [0, 0, 1]]])  # [B,N,P]
    swapped = own[..., [1, 0, 2]]
    low, high = (losses.pair_contrast(m, desc, bank, groups, 0.1) for m in (own, swapped))
    assert low < 0.01 < 5 < high
    # An object with one seen pair has nothing to tell apart.
    assert losses.pair_contrast(own, desc, bank, torch.tensor([[True, False, True]]), 0.1) == 0
