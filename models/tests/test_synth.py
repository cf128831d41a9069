"""The dataset generator: AGD20K layout, deterministic, with ambiguity and an Unseen split."""

import hashlib
import json

from sea import synth, world
from sea.dataset import load_split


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


def test_layout_vocabulary_and_splits(small_data):
    seen = load_split(small_data, "Seen")
    assert len(seen.objects) >= 10 and len(seen.actions) >= 12
    multi = {o for o in seen.objects if sum(1 for _, oo in seen.pairs if oo == o) >= 2}
    assert len(multi) >= 4
    for o in multi:  # ambiguous objects: each action touches a different part
        parts = [world.PAIRS[p] for p in seen.pairs if p[1] == o]
        assert len(parts) == len(set(parts))
    assert all(s.gt is not None for s in seen.test)
    assert all(len(s.captions) == 2 for s in seen.test)
    unseen = load_split(small_data, "Unseen")
    train_objs = {s.obj for s in unseen.train_ego}
    test_objs = {s.obj for s in unseen.test}
    assert test_objs and not (train_objs & test_objs)
    assert (small_data / "Seen/testset/GT").is_dir() and (small_data / "Seen/trainset/exocentric").is_dir()


def test_labels_are_real_agd20k_names():
    import pathlib

    # A copy of shared/agd20k/vocabulary.json (AGD20K's public label lists).
    v = json.loads((pathlib.Path(synth.__file__).parent / "agd20k_vocabulary.json").read_text())
    assert set(world.ACTIONS) <= set(v["seen_actions"])
    assert set(world.OBJECT_NAMES) <= set(v["objects"])
