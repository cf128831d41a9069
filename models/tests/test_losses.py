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


def test_pretraining_reads_images_only_and_frozen_encoders_stay_as_pretrained(small_data, tmp_path, monkeypatch):
    from PIL import Image

    from sea.config import load_config
    from sea.pretrain import backbone_prefixes, pretrain
    from sea.train import train

    opened = []
    real_open = Image.open
    monkeypatch.setattr(Image, "open", lambda fp, *a, **k: opened.append(str(fp)) or real_open(fp, *a, **k))
    r = pretrain(load_config("tiny", {"train.batch_size": 16}), small_data, tmp_path / "mim", epochs=2, log=lambda s: None)
    assert opened and all("/trainset/egocentric/" in p or "/trainset/exocentric/" in p for p in opened), opened[:3]
    first, last = r["history"][0], r["history"][-1]
    assert last["dino"] < first["dino"] and last["clip"] < first["clip"], (first, last)
    saved = torch.load(tmp_path / "mim" / "backbones.pt", weights_only=False)["state_dict"]
    assert saved and all(k.startswith(backbone_prefixes()) for k in saved)
    # Deterministic: a second run writes the same weights (make model's bundle is rebuilt bit for bit).
    pretrain(load_config("tiny", {"train.batch_size": 16}), small_data, tmp_path / "again", epochs=2, log=lambda s: None)
    again = torch.load(tmp_path / "again" / "backbones.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(again[k], v) for k, v in saved.items())
    cfg = load_config("tiny", {"train.batch_size": 16, "pretrained.backbones": str(tmp_path / "mim" / "backbones.pt"),
                               "train.freeze_pretrained": True})
    train(cfg, small_data, tmp_path / "weak", log=lambda s: None, max_steps=2)
    trained = torch.load(tmp_path / "weak" / "checkpoint.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(trained[k], v) for k, v in saved.items()), [k for k, v in saved.items() if not torch.equal(trained[k], v)][:3]
    # Everything else did train.
    assert not torch.equal(trained["to_clip.weight"], torch.zeros_like(trained["to_clip.weight"]))
