"""Text annotations of the synthetic world: templates with synonyms, object names and colours.

``describe(kind, rng, label=..., color=...)`` returns one sentence for an action segment, e.g.
"walk to the red chair", "sit down on the couch", "step up onto the platform". The choice among synonyms is
drawn from the given NumPy Generator, so a seeded world gets the same texts every time.
"""

from __future__ import annotations

import re

import numpy as np

# Names a person may use for each object label (first = the canonical one).
OBJECT_NAMES: dict[str, tuple[str, ...]] = {
    "chair": ("chair", "seat", "armchair"),
    "sofa": ("sofa", "couch", "settee"),
    "bed": ("bed",),
    "table": ("table", "desk"),
    "stool": ("stool", "small stool"),
    "platform": ("platform", "low platform", "podium"),
    "stairs": ("stairs", "steps", "staircase"),
}

_TEMPLATES: dict[str, tuple[str, ...]] = {
    "walk_to": (
        "walk to the {obj}",
        "go to the {obj}",
        "walk over to the {obj}",
        "head towards the {obj}",
        "move to the {obj}",
        "approach the {obj}",
    ),
    "walk": ("walk forward", "walk around the room", "take a walk", "stroll across the room", "walk ahead"),
    "walk_fast": ("walk quickly", "hurry across the room", "walk briskly"),
    "walk_slow": ("walk slowly", "stroll slowly", "amble across the room"),
    "turn": ("turn around", "turn to the side", "turn in place"),
    "sit": ("sit down on the {obj}", "sit on the {obj}", "take a seat on the {obj}", "have a seat on the {obj}"),
    "stand_up": ("stand up", "get up from the {obj}", "rise from the {obj}", "stand up from the {obj}"),
    "step_up": ("step up onto the {obj}", "climb onto the {obj}", "step onto the {obj}", "go up the {obj}"),
    "step_down": ("step down from the {obj}", "get down from the {obj}", "step off the {obj}", "go down the {obj}"),
    "idle": ("stand still", "wait", "stand and wait", "pause for a moment", "stay in place"),
    "sit_idle": ("stay seated", "sit still", "rest on the {obj}"),
    "lie": ("lie down on the {obj}", "lie on the {obj}"),
}
KINDS = tuple(_TEMPLATES)


def object_phrase(label: str, color: str | None, rng: np.random.Generator, color_prob: float = 0.6,
                  always_color: str | None = None) -> str:  # fmt: skip
    """'red chair', 'couch', ...: a synonym of the label, with its colour ``color`` some of the time
    (``color_prob``) and ``always_color`` every time. ``always_color`` draws nothing: a world or grounding file
    drawn with it has the same rooms, motions and views as one without, and only texts differ."""
    names = OBJECT_NAMES.get(label, (label,))
    name = names[int(rng.integers(len(names)))]
    if color and rng.random() < color_prob:
        return f"{color} {name}"
    return f"{always_color} {name}" if always_color else name


def distinguishing_color(obj, objects) -> str | None:
    """The colour a text must name for ``obj`` (its ``color_name``) when another of ``objects`` (objects with
    ``name``, ``label``, ``color_name``) has its label: "the chair" of a room with two chairs names neither,
    "the red chair" names one. None when its label is unique. Two objects of one label and one colour stay
    ambiguous: nothing in the texts tells them apart."""
    same = any(o.label == obj.label and o.name != obj.name for o in objects)
    return obj.color_name if same else None


def names_label(text: str, label: str) -> bool:
    """Whether ``text`` names an object of ``label``: one of its names (:data:`OBJECT_NAMES`; the label itself
    for labels not listed there) as whole words, case-insensitive. "sit on the couch" names a sofa; "take a
    walk" names nothing; a label "dining_table" is named by "dining table"."""
    def words(s: str) -> str:
        return f" {' '.join(re.findall(r'[a-z0-9]+', s.lower()))} "

    said = words(text)
    return any(words(n) in said for n in OBJECT_NAMES.get(label, ()) + (label,))


def describe(kind: str, rng: np.random.Generator, *, label: str | None = None, color: str | None = None,
             always_color: str | None = None) -> str:  # fmt: skip
    """One sentence for an action segment of ``kind`` (see ``KINDS``), naming the object when given: with its
    colour ``color`` some of the time and ``always_color`` always (:func:`object_phrase`)."""
    if kind not in _TEMPLATES:
        raise ValueError(f"unknown action kind {kind!r}; expected one of {KINDS}")
    options = _TEMPLATES[kind]
    if label is None:
        options = tuple(t for t in options if "{obj}" not in t) or options
    template = options[int(rng.integers(len(options)))]
    if "{obj}" in template:
        if label is None:
            raise ValueError(f"action kind {kind!r} needs an object label")
        return template.format(obj=object_phrase(label, color, rng, always_color=always_color))
    return template
