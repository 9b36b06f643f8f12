"""Text templates of the synthetic world."""

import numpy as np
import pytest

from scemos_jax.synth.texts import KINDS, OBJECT_NAMES, describe


def test_templates_name_objects_and_colours():
    rng = np.random.default_rng(0)
    texts = {describe("sit", rng, label="sofa", color="red") for _ in range(200)}
    assert all(any(n in t for n in OBJECT_NAMES["sofa"]) for t in texts)
    assert any("red" in t for t in texts) and any("red" not in t for t in texts)
    assert any("couch" in t for t in texts)  # synonyms are used
    assert len(texts) > 10


def test_deterministic_and_errors():
    a = [describe(k, np.random.default_rng(5), label="chair", color="blue") for k in KINDS]
    b = [describe(k, np.random.default_rng(5), label="chair", color="blue") for k in KINDS]
    assert a == b
    assert describe("walk", np.random.default_rng(0)) and "{" not in describe("idle", np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown action kind"):
        describe("fly", np.random.default_rng(0))
    with pytest.raises(ValueError, match="needs an object label"):
        describe("sit", np.random.default_rng(0))


def test_always_color_names_the_colour_and_draws_nothing():
    from types import SimpleNamespace as O

    from scemos_jax.synth.texts import distinguishing_color

    for seed in range(20):
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        for color in ("blue", None):
            plain = describe("walk_to", r1, label="chair", color=color)
            forced = describe("walk_to", r2, label="chair", color=color, always_color="blue")
            assert "blue" in forced and forced.replace("blue ", "") == plain.replace("blue ", "")
        assert r1.random() == r2.random()  # the same draws were made
    room = [O(name="c0", label="chair", color_name="red"), O(name="c1", label="chair", color_name="blue"),
            O(name="t0", label="table", color_name="red")]  # fmt: skip
    assert [distinguishing_color(o, room) for o in room] == ["red", "blue", None]


def test_names_label_finds_every_text_that_names_its_object():
    from scemos_jax.synth.texts import names_label

    rng = np.random.default_rng(0)
    for label in OBJECT_NAMES:
        for kind in ("walk_to", "sit", "step_up", "lie"):
            text = describe(kind, rng, label=label, color="red")
            assert names_label(text, label), (text, label)
            others = [o for o in OBJECT_NAMES if names_label(text, o)]
            assert set(others) <= {label, "chair"}, (text, others)  # "take a seat on the couch" says seat
    for kind in ("walk", "walk_fast", "turn", "idle"):
        text = describe(kind, rng)
        assert not any(names_label(text, o) for o in OBJECT_NAMES), text
    assert names_label("Walk to the COUCH.", "sofa") and not names_label("walk to the chairs", "chair")
    assert names_label("go to the dining table", "dining_table") and not names_label("go to the table", "bed")
