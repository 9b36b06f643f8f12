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
