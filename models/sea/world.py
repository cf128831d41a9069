"""The synthetic world: objects made of named parts, and which part each action touches.

Every label is a real AGD20K name (`shared/agd20k/vocabulary.json`). Shapes are given in an
object-local frame (x right, y down, the object roughly spans [-1, 1]); the renderer in
`sea.synth` poses, colours and rasterises them.

Primitives:
- ("poly", [(x, y), ...])            filled polygon
- ("ellipse", cx, cy, rx, ry)        filled ellipse
- ("ring", cx, cy, rx, ry, width)    ellipse outline
- ("grid", x0, y0, x1, y1, nx, ny)   a grid of small keys (keyboards)
"""

from __future__ import annotations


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
}

# (action, object) -> the part the action touches.
PAIRS: dict[tuple[str, str], str] = {
    ("cut_with", "knife"): "blade",
    ("hold", "knife"): "handle",
    ("cut_with", "scissors"): "blades",
    ("hold", "scissors"): "handles",
    ("drink_with", "cup"): "rim",
    ("hold", "cup"): "handle",
    ("drink_with", "wine_glass"): "rim",
    ("hold", "wine_glass"): "stem",
    ("hold", "bottle"): "body",
    ("pour", "bottle"): "neck",
    ("open", "bottle"): "cap",
    ("hit", "axe"): "head",
    ("hold", "axe"): "handle",
    ("hit", "hammer"): "head",
    ("hold", "hammer"): "handle",
    ("hit", "tennis_racket"): "head",
    ("hold", "tennis_racket"): "handle",
    ("hit", "baseball_bat"): "barrel",
    ("hold", "baseball_bat"): "handle",
    ("eat", "apple"): "body",
    ("brush_with", "toothbrush"): "bristles",
    ("hold", "toothbrush"): "handle",
    ("type_on", "keyboard"): "keys",
    ("type_on", "laptop"): "keys",
    ("beat", "drum"): "head",
    ("text_on", "cell_phone"): "screen",
    ("talk_on", "cell_phone"): "earpiece",
    ("sit_on", "chair"): "seat",
    ("hold", "book"): "spine",
    ("open", "book"): "edge",
    ("drag", "suitcase"): "handle",
}

ACTIONS: list[str] = sorted({a for a, _ in PAIRS})
OBJECT_NAMES: list[str] = sorted(OBJECTS)

# Each action's scene cue: a prop (shape, RGB) near the object. In real egocentric footage the
# scene says what the agent is about to do (a cutting board next to the knife); synthetic
# scenes carry that intent as a prop, so that "cut with" and "hold" the same knife are
# distinguishable from the egocentric view alone.
CONTEXT_PROPS: dict[str, tuple[str, tuple[int, int, int]]] = {
    "beat": ("star", (230, 40, 40)),
    "brush_with": ("drop", (60, 140, 255)),
    "cut_with": ("board", (150, 95, 45)),
    "drag": ("arrow", (255, 150, 0)),
    "drink_with": ("drop", (30, 200, 220)),
    "eat": ("plate", (245, 245, 245)),
    "hit": ("star", (255, 220, 0)),
    "hold": ("ring", (170, 60, 220)),
    "open": ("arrow", (40, 200, 80)),
    "pour": ("drop", (120, 60, 200)),
    "sit_on": ("board", (90, 90, 200)),
    "talk_on": ("ring", (255, 90, 170)),
    "text_on": ("plate", (60, 220, 120)),
    "type_on": ("cross", (30, 30, 30)),
}

# Unseen split (AGD20K style): these objects appear only at test time. They are the
# world's objects that AGD20K itself holds out (`unseen_split_objects.test`).
UNSEEN_TEST_OBJECTS: list[str] = ["axe", "cup", "knife", "laptop"]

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
    """The (action, object) pairs of `split` ("Seen" | "Unseen"), `subset` ("trainset" | "testset")."""
    pairs = sorted(PAIRS)
    if split == "Seen":
        return pairs
    test = subset == "testset"
    return [p for p in pairs if (p[1] in UNSEEN_TEST_OBJECTS) == test]
