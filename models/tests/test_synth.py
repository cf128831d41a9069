"""The dataset generator: AGD20K layout, deterministic, with ambiguity and an Unseen split."""

import hashlib
import json

import numpy as np

from sea import synth, world
from sea.config import load_config
from sea.dataset import load_split
from sea.train import build_tokenizer


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_generation_is_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        synth.generate(out, seed=3, train_per_pair=1, exo_per_pair=1, test_per_pair=1)
    assert _digest(a) == _digest(b)
    synth.generate(tmp_path / "c", seed=4, train_per_pair=1, exo_per_pair=1, test_per_pair=1)
    assert _digest(tmp_path / "c") != _digest(a)


def test_the_world_is_large_and_ambiguous():
    assert len(world.ACTIONS) >= 24 and len(world.OBJECT_NAMES) >= 30 and len(world.PAIRS) >= 60
    per_object = {o: [a for a, oo in world.PAIRS if oo == o] for o in world.OBJECT_NAMES}
    assert sum(len(a) >= 3 for a in per_object.values()) >= 15
    for (action, obj), part in world.PAIRS.items():
        assert part in world.OBJECTS[obj], (action, obj)
    c = synth.counts(sorted(world.PAIRS), 30)
    assert max(c.values()) >= 8 * min(c.values())  # long-tailed, as AGD20K's


def test_egocentric_images_carry_no_action_cue():
    """The same draw of a cup for "hold" and for "pour" is the same image: only the GT differs
    (the cue is in the exocentric images, which show the gesture)."""
    def draw(action, exo=False, points=False):
        img, gt = synth.render(synth._rng(0, "x"), action, "cup", exo=exo, points=points)
        return np.asarray(img), gt
    (hold, hold_gt), (pour, pour_gt) = draw("hold"), draw("pour")
    assert (hold == pour).all() and not np.allclose(hold_gt, pour_gt)
    assert not (draw("hold", exo=True)[0] == draw("pour", exo=True)[0]).all()
    # Test GT: blurred points on the part, not the blurred part mask.
    _, mask = draw("hold")
    _, points = draw("hold", points=True)
    assert mask[np.unravel_index(points.argmax(), points.shape)] > 0.5
    assert (points > 0.5).sum() < 0.8 * (mask > 0.5).sum()


def test_layout_and_splits_follow_agd20k(small_data):
    seen = load_split(small_data, "Seen")
    assert seen.pairs == sorted(world.PAIRS)
    assert all(s.gt is not None for s in seen.test)
    assert all(len(s.captions) == 2 for s in seen.test)
    assert load_split(small_data, "Seen", "valset").test
    unseen = load_split(small_data, "Unseen")
    train_objs = {s.obj for s in unseen.train_ego}
    test_objs = {s.obj for s in unseen.test}
    assert test_objs == set(world.UNSEEN_TEST_OBJECTS) and not (train_objs & test_objs)
    # The vocabulary and the tokenizer are the training split's: no test object in either.
    assert not test_objs & set(unseen.objects) and not test_objs & {o for _, o in unseen.pairs}
    tok = build_tokenizer(load_config("tiny"), unseen)
    vocab = tok.get_vocab()
    assert "knife" not in vocab and "hammer" in vocab
    assert (small_data / "Seen/testset/GT").is_dir() and (small_data / "Seen/trainset/exocentric").is_dir()


def test_labels_are_real_agd20k_names():
    import pathlib

    # AGD20K's public label lists (sources: docs/evaluation.md).
    v = json.loads((pathlib.Path(synth.__file__).parent / "agd20k_vocabulary.json").read_text())
    assert set(world.ACTIONS) <= set(v["seen_actions"])
    assert set(world.OBJECT_NAMES) <= set(v["objects"])


def test_unseen_parts_look_like_parts_seen_in_training():
    """Unseen transfer is possible in principle: for most Unseen test pairs, the touched part's
    kind is touched by the same action on some training object, and a kind looks alike across
    objects (one colour family and texture)."""
    train = {(a, world.part_kind(world.PAIRS[(a, o)])) for a, o in world.split_pairs("Unseen", "trainset")}
    test = world.split_pairs("Unseen", "testset")
    hits = [p for p in test if (p[0], world.part_kind(world.PAIRS[p])) in train]
    assert len(hits) >= 0.75 * len(test), sorted(set(test) - set(hits))
    handles = [o for o, parts in world.OBJECTS.items() if "handle" in parts]
    assert len(handles) >= 8
    colours = np.array([synth._part_colour(synth._rng(0, o), o, "handle") for o in handles], float)
    others = np.array([synth._part_colour(synth._rng(0, o), o, "body") for o in handles if "body" in world.OBJECTS[o]], float)
    # Handles are closer to one another than to bodies, and all wear the grip stripes.
    spread = np.linalg.norm(colours - colours.mean(0), axis=1).mean()
    assert spread < np.linalg.norm(others.mean(0) - colours.mean(0)), (spread, colours, others)
    assert {synth.part_texture(p) for p in ("handle", "handles", "grip", "handlebar")} == {"stripes"}


def test_test_sets_carry_oracle_masks_and_the_parts_of_pairs(small_data):
    seen = load_split(small_data, "Seen")
    assert seen.parts == world.PAIRS
    assert all(set(s.masks) == {"object", "part"} for s in seen.test)
    unseen = load_split(small_data, "Unseen")
    assert set(unseen.parts) == set(world.split_pairs("Unseen", "trainset")) | set(world.split_pairs("Unseen", "testset"))
    s = seen.test[0]
    from sea.dataset import load_gt
    gt, part, whole = load_gt(s.gt, 64), load_gt(s.masks["part"], 64), load_gt(s.masks["object"], 64)
    # The GT's peak lies on the part and on the object; the part lies on the object.
    peak = np.unravel_index(gt.argmax(), gt.shape)
    assert part[peak] > 0.3 and whole[peak] > 0.3, (part[peak], whole[peak])
    assert whole[part > 0.5].min() > 0.2
