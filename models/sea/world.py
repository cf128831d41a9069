"""The synthetic world: objects made of named parts, and which part each action touches.

Every label is a real AGD20K name (`sea/agd20k_vocabulary.json`; its sources are in
`docs/evaluation.md`). Shapes are given in an
object-local frame (x right, y down, the object roughly spans [-1, 1]); the renderer in
`sea.synth` poses, colours and rasterises them.

Primitives:
- ("poly", [(x, y), ...])            filled polygon
- ("ellipse", cx, cy, rx, ry)        filled ellipse
- ("ring", cx, cy, rx, ry, width)    ellipse outline
- ("grid", x0, y0, x1, y1, nx, ny)   a grid of small keys (keyboards)
"""

from __future__ import annotations

import json
from pathlib import Path


def _rect(x0: float, y0: float, x1: float, y1: float):
    return ("poly", [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


# object -> {part: [primitives]}; dict order is drawing order (later parts on top).
OBJECTS: dict[str, dict[str, list]] = {
    "knife": {
        "handle": [_rect(-1.0, -0.12, -0.2, 0.12)],
        "blade": [("poly", [(-0.2, -0.1), (1.0, -0.02), (0.92, 0.1), (-0.2, 0.14)])],
    },
    "scissors": {
        "handles": [("ring", -0.55, -0.2, 0.32, 0.16, 0.09), ("ring", -0.55, 0.2, 0.32, 0.16, 0.09)],
        "blades": [
            ("poly", [(-0.22, -0.08), (1.0, -0.1), (1.0, -0.04), (-0.22, 0.04)]),
            ("poly", [(-0.22, -0.04), (1.0, 0.05), (0.98, 0.11), (-0.22, 0.08)]),
        ],
    },
    "cup": {
        "body": [("poly", [(-0.5, -0.6), (0.5, -0.6), (0.4, 0.65), (-0.4, 0.65)])],
        "handle": [("ring", 0.62, 0.0, 0.22, 0.3, 0.1)],
        "rim": [("ellipse", 0.0, -0.6, 0.5, 0.13)],
    },
    "wine_glass": {
        "bowl": [("ellipse", 0.0, -0.45, 0.42, 0.4)],
        "rim": [("ellipse", 0.0, -0.82, 0.36, 0.08)],
        "stem": [_rect(-0.05, -0.08, 0.05, 0.76)],
        "base": [("ellipse", 0.0, 0.8, 0.36, 0.08)],
    },
    "bottle": {
        "body": [_rect(-0.35, -0.2, 0.35, 1.0)],
        "neck": [("poly", [(-0.35, -0.2), (-0.12, -0.58), (0.12, -0.58), (0.35, -0.2)]), _rect(-0.12, -0.85, 0.12, -0.58)],
        "cap": [_rect(-0.15, -1.0, 0.15, -0.85)],
    },
    "axe": {
        "handle": [_rect(-1.0, -0.06, 0.85, 0.06)],
        "head": [("poly", [(0.45, -0.1), (0.85, -0.1), (1.0, -0.55), (0.5, -0.42)]), _rect(0.45, -0.1, 0.85, 0.1)],
    },
    "hammer": {
        "handle": [_rect(-1.0, -0.07, 0.65, 0.07)],
        "head": [_rect(0.6, -0.38, 0.95, 0.38)],
    },
    "tennis_racket": {
        "handle": [_rect(-1.0, -0.07, -0.05, 0.07)],
        "head": [("ellipse", 0.45, 0.0, 0.48, 0.36), ("ring", 0.45, 0.0, 0.5, 0.38, 0.08)],
    },
    "baseball_bat": {
        "handle": [("poly", [(-1.0, -0.05), (-0.3, -0.06), (-0.3, 0.06), (-1.0, 0.05)])],
        "taper": [("poly", [(-0.3, -0.06), (0.2, -0.1), (0.2, 0.1), (-0.3, 0.06)])],
        "barrel": [("poly", [(0.2, -0.1), (1.0, -0.16), (1.0, 0.16), (0.2, 0.1)])],
    },
    "apple": {
        "body": [("ellipse", 0.0, 0.05, 0.62, 0.56)],
        "stem": [_rect(-0.03, -0.72, 0.03, -0.46)],
        "leaf": [("ellipse", 0.17, -0.62, 0.16, 0.06)],
    },
    "toothbrush": {
        "handle": [_rect(-1.0, -0.05, 0.55, 0.05)],
        "head": [_rect(0.55, -0.06, 1.0, 0.06)],
        "bristles": [_rect(0.6, -0.24, 0.98, -0.06)],
    },
    "keyboard": {
        "frame": [_rect(-1.0, -0.42, 1.0, 0.42)],
        "keys": [("grid", -0.9, -0.32, 0.9, 0.32, 10, 4)],
    },
    "laptop": {
        "screen": [("poly", [(-0.8, -0.9), (0.8, -0.9), (0.8, 0.0), (-0.8, 0.0)])],
        "base": [("poly", [(-0.8, 0.0), (0.8, 0.0), (1.0, 0.55), (-1.0, 0.55)])],
        "keys": [("grid", -0.62, 0.08, 0.62, 0.42, 9, 3)],
    },
    "drum": {
        "body": [_rect(-0.6, -0.3, 0.6, 0.65)],
        "head": [("ellipse", 0.0, -0.3, 0.6, 0.18)],
    },
    "cell_phone": {
        "body": [_rect(-0.32, -0.62, 0.32, 0.62)],
        "screen": [_rect(-0.26, -0.42, 0.26, 0.52)],
        "earpiece": [_rect(-0.32, -0.62, 0.32, -0.44)],
    },
    "chair": {
        "legs": [_rect(-0.48, 0.1, -0.4, 0.9), _rect(0.4, 0.1, 0.48, 0.9)],
        "back": [_rect(-0.5, -0.85, -0.38, 0.05)],
        "seat": [_rect(-0.5, 0.0, 0.55, 0.14)],
    },
    "book": {
        "cover": [_rect(-0.6, -0.8, 0.6, 0.8)],
        "spine": [_rect(-0.72, -0.8, -0.6, 0.8)],
        "edge": [_rect(0.42, -0.8, 0.6, 0.8)],
    },
    "suitcase": {
        "body": [_rect(-0.7, -0.5, 0.7, 0.8)],
        "handle": [("ring", 0.0, -0.62, 0.28, 0.14, 0.08)],
        "wheels": [("ellipse", -0.55, 0.88, 0.09, 0.09), ("ellipse", 0.55, 0.88, 0.09, 0.09)],
    },
    "fork": {
        "handle": [_rect(-1.0, -0.06, 0.3, 0.06)],
        "tines": [("poly", [(0.3, -0.18), (0.5, -0.18), (0.5, 0.18), (0.3, 0.18)]),
                  _rect(0.5, -0.18, 1.0, -0.12), _rect(0.5, -0.06, 1.0, 0.0),
                  _rect(0.5, 0.06, 1.0, 0.12), _rect(0.5, 0.16, 1.0, 0.2)],
    },
    "bowl": {
        "body": [("poly", [(-0.9, -0.15), (0.9, -0.15), (0.6, 0.5), (-0.6, 0.5)])],
        "foot": [_rect(-0.3, 0.5, 0.3, 0.62)],
        "inside": [("ellipse", 0.0, -0.15, 0.9, 0.25)],
    },
    "banana": {
        "body": [("poly", [(-0.9, -0.35), (-0.5, 0.1), (0.0, 0.3), (0.5, 0.1), (0.85, -0.3),
                           (0.7, -0.05), (0.3, 0.1), (0.0, 0.12), (-0.4, 0.0), (-0.8, -0.45)])],
        "tip": [_rect(0.78, -0.45, 0.95, -0.25)],
    },
    "orange": {
        "body": [("ellipse", 0.0, 0.0, 0.65, 0.65)],
        "navel": [("ellipse", 0.0, -0.55, 0.08, 0.06)],
        "leaf": [("ellipse", 0.18, -0.68, 0.18, 0.06)],
    },
    "carrot": {
        "body": [("poly", [(-0.75, -0.2), (0.7, -0.04), (0.7, 0.04), (-0.75, 0.2)])],
        "tip": [("poly", [(0.7, -0.04), (1.0, 0.0), (0.7, 0.04)]), _rect(0.55, -0.06, 0.72, 0.06)],
        "leaves": [("poly", [(-0.75, -0.1), (-1.0, -0.4), (-0.95, 0.0), (-1.0, 0.4), (-0.75, 0.1)])],
    },
    "pen": {
        "barrel": [_rect(-1.0, -0.07, 0.35, 0.07)],
        "grip": [_rect(0.35, -0.08, 0.75, 0.08)],
        "tip": [("poly", [(0.75, -0.08), (1.0, 0.0), (0.75, 0.08)])],
    },
    "camera": {
        "body": [_rect(-0.8, -0.45, 0.8, 0.5)],
        "lens": [("ellipse", 0.0, 0.05, 0.35, 0.35)],
        "button": [_rect(0.45, -0.62, 0.7, -0.45)],
    },
    "frisbee": {
        "disc": [("ellipse", 0.0, 0.0, 0.85, 0.45)],
        "rim": [("ring", 0.0, 0.0, 0.85, 0.45, 0.1)],
    },
    "soccer_ball": {
        "ball": [("ellipse", 0.0, 0.0, 0.65, 0.65)],
        "patch": [("ellipse", 0.0, 0.0, 0.18, 0.18)],
    },
    "rugby_ball": {
        "ball": [("ellipse", 0.0, 0.0, 0.9, 0.5)],
        "laces": [_rect(-0.3, -0.05, 0.3, 0.05)],
    },
    "skateboard": {
        "wheels": [("ellipse", -0.6, 0.25, 0.1, 0.1), ("ellipse", 0.6, 0.25, 0.1, 0.1)],
        "deck": [("poly", [(-1.0, -0.05), (-0.85, -0.15), (0.85, -0.15), (1.0, -0.05), (0.85, 0.12), (-0.85, 0.12)])],
    },
    "bench": {
        "legs": [_rect(-0.85, 0.1, -0.75, 0.6), _rect(0.75, 0.1, 0.85, 0.6)],
        "back": [_rect(-0.95, -0.55, 0.95, -0.3)],
        "seat": [_rect(-0.95, -0.05, 0.95, 0.12)],
    },
    "bed": {
        "frame": [_rect(-1.0, -0.6, -0.85, 0.55)],
        "mattress": [_rect(-0.85, -0.1, 1.0, 0.25)],
        "pillow": [("ellipse", -0.6, -0.2, 0.22, 0.1)],
        "edge": [_rect(-0.85, 0.25, 1.0, 0.42)],
    },
    "microwave": {
        "body": [_rect(-0.9, -0.55, 0.9, 0.55)],
        "door": [_rect(-0.8, -0.45, 0.35, 0.45)],
        "panel": [_rect(0.45, -0.45, 0.8, 0.45)],
        "handle": [_rect(0.25, -0.3, 0.33, 0.3)],
    },
    "refrigerator": {
        "body": [_rect(-0.55, -1.0, 0.55, 1.0)],
        "seam": [_rect(-0.55, -0.32, 0.55, -0.28)],
        "handle": [_rect(0.38, -0.85, 0.45, -0.45), _rect(0.38, -0.15, 0.45, 0.4)],
    },
    "golf_clubs": {
        "shaft": [_rect(-0.5, -0.03, 0.85, 0.03)],
        "grip": [_rect(-1.0, -0.06, -0.5, 0.06)],
        "head": [("poly", [(0.8, -0.05), (1.0, -0.1), (1.0, 0.25), (0.85, 0.2)])],
    },
    "bicycle": {
        "wheels": [("ring", -0.62, 0.35, 0.36, 0.36, 0.06), ("ring", 0.62, 0.35, 0.36, 0.36, 0.06)],
        "frame": [("poly", [(-0.62, 0.35), (-0.15, -0.2), (0.5, -0.2), (0.62, 0.35), (0.45, 0.35), (0.38, -0.08),
                            (-0.1, -0.08), (-0.5, 0.4)])],
        "seat": [_rect(-0.3, -0.36, 0.0, -0.26)],
        "handlebar": [_rect(0.42, -0.5, 0.72, -0.4)],
    },
    "motorcycle": {
        "wheels": [("ellipse", -0.62, 0.42, 0.32, 0.32), ("ellipse", 0.62, 0.42, 0.32, 0.32)],
        "body": [("poly", [(-0.7, 0.2), (-0.4, -0.15), (0.5, -0.2), (0.75, 0.2), (0.2, 0.35), (-0.4, 0.35)])],
        "seat": [_rect(-0.55, -0.32, 0.05, -0.16)],
        "handlebar": [_rect(0.4, -0.52, 0.75, -0.42)],
    },
    "skis": {
        "skis": [_rect(-1.0, -0.22, 1.0, -0.1), _rect(-1.0, 0.1, 1.0, 0.22)],
        "bindings": [_rect(-0.15, -0.26, 0.15, -0.06), _rect(-0.15, 0.06, 0.15, 0.26)],
    },
}

# (action, object) -> the part the action touches. Every pair is one of AGD20K's (tested);
# most objects afford several actions, often on the same part (drink with / sip / pour at a
# cup's rim), so the egocentric view alone does not say which one is meant.
PAIRS: dict[tuple[str, str], str] = {
    ("cut_with", "knife"): "blade", ("hold", "knife"): "handle", ("stick", "knife"): "blade", ("wash", "knife"): "blade",
    ("cut_with", "scissors"): "blades", ("hold", "scissors"): "handles",
    ("drink_with", "cup"): "rim", ("hold", "cup"): "handle", ("pour", "cup"): "rim", ("sip", "cup"): "rim",
    ("wash", "cup"): "body",
    ("drink_with", "wine_glass"): "rim", ("hold", "wine_glass"): "stem", ("pour", "wine_glass"): "bowl",
    ("sip", "wine_glass"): "rim", ("wash", "wine_glass"): "bowl",
    ("drink_with", "bottle"): "neck", ("hold", "bottle"): "body", ("open", "bottle"): "cap", ("pour", "bottle"): "neck",
    ("sip", "bottle"): "neck",
    ("hit", "axe"): "head", ("hold", "axe"): "handle",
    ("hit", "hammer"): "head", ("hold", "hammer"): "handle",
    ("hit", "tennis_racket"): "head", ("hold", "tennis_racket"): "handle", ("swing", "tennis_racket"): "handle",
    ("hit", "baseball_bat"): "barrel", ("hold", "baseball_bat"): "handle", ("swing", "baseball_bat"): "handle",
    ("cut", "apple"): "body", ("eat", "apple"): "body", ("peel", "apple"): "body",
    ("brush_with", "toothbrush"): "bristles", ("hold", "toothbrush"): "handle", ("wash", "toothbrush"): "head",
    ("type_on", "keyboard"): "keys",
    ("type_on", "laptop"): "keys",
    ("beat", "drum"): "head",
    ("take_photo", "cell_phone"): "screen", ("talk_on", "cell_phone"): "earpiece", ("text_on", "cell_phone"): "screen",
    ("sit_on", "chair"): "seat",
    ("hold", "book"): "spine", ("open", "book"): "edge",
    ("drag", "suitcase"): "handle", ("hold", "suitcase"): "handle", ("open", "suitcase"): "body",
    ("pack", "suitcase"): "body", ("pick_up", "suitcase"): "handle",
    ("hold", "fork"): "handle", ("lift", "fork"): "handle", ("stick", "fork"): "tines", ("wash", "fork"): "tines",
    ("hold", "bowl"): "body", ("stir", "bowl"): "inside", ("wash", "bowl"): "inside",
    ("cut", "banana"): "body", ("eat", "banana"): "tip", ("peel", "banana"): "tip",
    ("cut", "orange"): "body", ("eat", "orange"): "body", ("peel", "orange"): "body", ("wash", "orange"): "body",
    ("cut", "carrot"): "body", ("eat", "carrot"): "tip", ("peel", "carrot"): "body", ("wash", "carrot"): "body",
    ("write", "pen"): "grip",
    ("take_photo", "camera"): "button",
    ("catch", "frisbee"): "rim", ("hold", "frisbee"): "rim", ("throw", "frisbee"): "rim",
    ("catch", "soccer_ball"): "ball", ("kick", "soccer_ball"): "ball", ("throw", "soccer_ball"): "ball",
    ("catch", "rugby_ball"): "ball", ("kick", "rugby_ball"): "ball", ("throw", "rugby_ball"): "ball",
    ("carry", "skateboard"): "deck", ("hold", "skateboard"): "deck", ("jump", "skateboard"): "deck",
    ("sit_on", "skateboard"): "deck",
    ("lie_on", "bench"): "seat", ("sit_on", "bench"): "seat",
    ("lie_on", "bed"): "mattress", ("sit_on", "bed"): "edge",
    ("open", "microwave"): "handle",
    ("open", "refrigerator"): "handle",
    ("hold", "golf_clubs"): "grip", ("swing", "golf_clubs"): "grip",
    ("push", "bicycle"): "handlebar", ("ride", "bicycle"): "seat", ("sit_on", "bicycle"): "seat",
    ("push", "motorcycle"): "handlebar", ("ride", "motorcycle"): "seat", ("sit_on", "motorcycle"): "seat",
    ("carry", "skis"): "skis", ("hold", "skis"): "skis", ("jump", "skis"): "bindings", ("pick_up", "skis"): "skis",
}

# Part kinds: parts that look alike across objects, as real ones do (a handle looks like a
# handle: the renderer gives a kind one colour family and texture, varied per object). A part
# is its own kind unless listed here. What an Unseen model can transfer rests on this.
PART_KINDS: dict[str, str] = {"handles": "handle", "grip": "handle", "handlebar": "handle",
                              "blades": "blade", "tines": "blade", "mattress": "seat", "skis": "deck",
                              "leaves": "leaf"}


def part_kind(part: str) -> str:
    """The kind of a part name ("handles" -> "handle")."""
    return PART_KINDS.get(part, part)


ACTIONS: list[str] = sorted({a for a, _ in PAIRS})
OBJECT_NAMES: list[str] = sorted(OBJECTS)

# How a person performs each action in the exocentric images: the hand's form and the side
# the arm comes from. This is the only action cue in the data (egocentric images show the
# object alone, as AGD20K's do); several actions share a gesture, as real ones look alike.
HANDS = ("grip", "pinch", "palm", "fist")
SIDES = ("bottom", "top", "left", "right")


def gesture(action: str) -> tuple[str, str]:
    """(hand form, arm side) of `action` in exocentric images; fixed per action."""
    i = ACTIONS.index(action)
    return HANDS[i % len(HANDS)], SIDES[(i // len(HANDS)) % len(SIDES)]


# Long-tailed image counts, as AGD20K's: a pair's weight is its action's AGD20K test-image
# count shared among the action's AGD20K pairs (`sea/agd20k_vocabulary.json`: AGD20K's public
# label lists and counts, sources in `docs/evaluation.md`).
_AGD20K = json.loads((Path(__file__).parent / "agd20k_vocabulary.json").read_text())


def pair_weight(action: str) -> float:
    """Relative frequency of one pair of `action` (AGD20K's per-pair share of its action)."""
    images = _AGD20K["dataset_counts"]["seen_test_per_action"][action]
    return images / sum(1 for a, _ in _AGD20K["seen_pairs"] if a == action)


# Unseen split (AGD20K's): these objects appear only at test time — AGD20K's own unseen test
# objects among ours (`unseen_split_objects.test`); drum and pen, whose actions have no other
# object, are left out of the Unseen split as AGD20K leaves them out.
UNSEEN_TEST_OBJECTS: list[str] = ["axe", "banana", "bed", "bicycle", "camera", "cup", "golf_clubs", "knife",
                                  "laptop", "refrigerator", "skis", "soccer_ball"]
UNUSED_IN_UNSEEN: list[str] = ["drum", "pen"]

# Caption styles; {part} is the touched part, for the longer forms.
CAPTION_STYLES: list[str] = [
    "I will {action} the {object}",
    "I'm going to {action} the {object} by its {part}",
    "I am about to {action} the {object}",
    "Next, I {action} the {object}",
]


def phrase(label: str) -> str:
    """Display phrase of an AGD20K label ("cut_with" -> "cut with")."""
    return label.replace("_", " ")


def split_pairs(split: str, subset: str) -> list[tuple[str, str]]:
    """The (action, object) pairs of `split` ("Seen" | "Unseen"), `subset` ("trainset" |
    "testset" | "valset")."""
    pairs = sorted(PAIRS)
    if split == "Seen":
        return pairs
    train = subset == "trainset"
    return [p for p in pairs if p[1] not in UNUSED_IN_UNSEEN and (p[1] in UNSEEN_TEST_OBJECTS) != train]
