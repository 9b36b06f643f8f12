"""The built-in synthetic world: physical limits, scene dependence, determinism (issue 3's must-shows)."""

import dataclasses
import filecmp
import functools
import os
import re

import numpy as np
import pytest

from scemos_jax.data.format import load_dataset
from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_JOINTS, JOINT
from scemos_jax.synth.furniture import scene_boxes
from scemos_jax.synth.navigation import surface_height
from scemos_jax.synth.world import WorldConfig, build_world

CFG = WorldConfig(num_scenes=5, sequences_per_scene=2, seconds=(12.0, 25.0))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("world") / "w", CFG, seed=3, progress=False)


def _surface(ds, scene):
    meta = ds.scene_meta(scene)
    return functools.partial(surface_height, meta, boxes=scene_boxes(meta))


def test_structure_and_texts(world):
    assert len(world.scenes) == 5 and [s.split for s in world.scenes] == ["train"] * 3 + ["val", "test"]
    lengths = np.array([s.length for s in world.sequences]) / 20
    assert lengths.min() >= 8 and lengths.max() <= 70
    for s in world.sequences:
        assert s.texts, s.id
        covered = sum(t.end - t.start for t in s.texts)
        assert covered >= 0.9 * s.length  # every action segment has its text
    texts = " | ".join(world.texts)
    assert any(w in texts for w in ("sit", "seat")) and any(w in texts for w in ("step", "climb", "go up"))
    # the texts of segments that act on an object name it (by one of its label's words; "stand up" may not),
    # and the only colour a text names is its object's own
    from scemos_jax.synth.rooms import PALETTE
    from scemos_jax.synth.texts import OBJECT_NAMES

    by_label = by_colour = 0
    for seq in world.sequences:
        meta = world.scene_meta(seq.scene)
        for g in (g for g in world.info["sequences"][seq.id]["segments"] if g["object"]):
            obj, words = meta.object(g["object"]), g["text"].split()
            colours = {c for c in PALETTE if c in words}
            assert colours <= {obj.color_name}, (g["text"], obj.color_name)
            by_colour += bool(colours)
            by_label += any(name in g["text"] for name in OBJECT_NAMES.get(obj.label, (obj.label,)))
    assert by_label > 0 and by_colour > 0


def test_planted_feet_do_not_slide(world):
    speeds = []
    for i in range(len(world.sequences)):
        a = world.sequence_arrays(i)
        feet = a["positions"][:, list(FOOT_JOINTS)]  # [T, 4, 3]
        v = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * 20  # m/s
        c = (a["contacts"][1:] > 0) & (a["contacts"][:-1] > 0)
        speeds.append(v[c])
    speeds = np.concatenate(speeds)
    assert len(speeds) > 1000
    assert speeds.mean() < 0.02  # mean foot speed during contact < 2 cm/s


def test_no_joint_sinks_into_floor_or_furniture(world):
    worst = 0.0
    for i, s in enumerate(world.sequences):
        pos = world.sequence_arrays(i)["positions"]
        surf = _surface(world, s.scene)(pos[..., 0].ravel(), pos[..., 2].ravel()).reshape(pos.shape[:2])
        worst = max(worst, float((surf - pos[..., 1]).max()))
    assert worst < 0.01


def _segments(world, kinds):
    for i, s in enumerate(world.sequences):
        for g in world.info["sequences"][s.id]["segments"]:
            if g["kind"] in kinds:
                yield i, s, g


def test_seated_pelvis_follows_seat_height(world):
    seat, pelvis = [], []
    for i, s, g in _segments(world, ("sit_idle",)):
        pos = world.sequence_arrays(i)["positions"]
        seat.append(world.scene_meta(s.scene).object(g["object"]).top_height)
        pelvis.append(float(np.median(pos[g["start"] : g["stop"], 0, 1])))
    seat, pelvis = np.array(seat), np.array(pelvis)
    assert len(seat) >= 5 and np.ptp(seat) > 0.05
    np.testing.assert_allclose(pelvis - seat, 0.10, atol=0.02)
    assert np.corrcoef(seat, pelvis)[0, 1] > 0.9


def test_stance_feet_track_step_heights(world):
    height, ankle = [], []
    for i, _s, g in _segments(world, ("step_up", "step_down")):
        pos = world.sequence_arrays(i)["positions"]
        end = g["stop"] - 1  # standing on the target surface at the end of the step
        height.append(g["target"]["height"])
        ankle.append(float(pos[end, [JOINT["left_ankle"], JOINT["right_ankle"]], 1].mean()) - ANKLE_HEIGHT)
    height, ankle = np.array(height), np.array(ankle)
    assert len(height) >= 5 and np.ptp(height) > 0.1
    np.testing.assert_allclose(ankle, height, atol=0.03)
    assert np.corrcoef(height, ankle)[0, 1] > 0.9


def test_same_seed_byte_identical_other_seed_differs(world, tmp_path):
    small = WorldConfig(num_scenes=3, sequences_per_scene=1, seconds=(8.0, 10.0))
    a = build_world(tmp_path / "a", small, seed=11, progress=False)
    b = build_world(tmp_path / "b", small, seed=11, progress=False)
    c = build_world(tmp_path / "c", small, seed=12, progress=False)
    files = sorted(os.path.relpath(os.path.join(d, f), a.root) for d, _, fs in os.walk(a.root) for f in fs)
    match, mismatch, errors = filecmp.cmpfiles(a.root, b.root, files, shallow=False)
    assert not mismatch and not errors and len(match) == len(files) > 10
    assert a.scene_meta("room_0000") != c.scene_meta("room_0000")
    assert load_dataset(c.root).num_frames != a.num_frames


def _footprint_distance(meta, name, xz):
    o = meta.object(name)
    lo, hi = np.asarray(o.box_min)[[0, 2]], np.asarray(o.box_max)[[0, 2]]
    return float(np.linalg.norm(np.maximum(np.maximum(lo - xz, xz - hi), 0.0)))


def test_annotations_name_their_target_and_a_walk_to_it_ends_within_half_a_metre(world):
    """Every annotation that names an object carries it as its target; a walk to an object (and a sit or a step
    onto it) ends with the pelvis within the evaluation's 0.5 m goal radius of the object's footprint."""
    kinds, walks = set(), 0
    for s in world.sequences:
        meta = world.scene_meta(s.scene)
        pelvis = world.positions[s.offset : s.offset + s.length, 0]
        for t in s.texts:
            assert t.interaction is not None, (s.id, t)
            kinds.add(t.interaction)
            if t.target is None:
                assert t.interaction in ("walk", "turn", "idle"), (s.id, t)
                continue
            obj = meta.object(t.target)
            if obj.color_name in t.text or obj.label in t.text:  # texts that name an object name this one
                assert t.interaction != "walk"
            if t.interaction in ("walk_to", "sit", "step_up"):
                walks += t.interaction == "walk_to"
                d = _footprint_distance(meta, t.target, pelvis[t.end - 1, [0, 2]])
                assert d <= 0.45, (s.id, t, d)
    assert {"walk_to", "sit", "stand_up"} <= kinds and walks >= 5


def test_texts_tell_apart_objects_that_share_a_label(world, tmp_path):
    """A text naming an object whose label another piece of furniture of the room has names its colour
    (``distinct_texts``, the default); ``distinct_texts=False`` draws the same rooms and motions, and its texts
    differ only by the colour words the default adds."""
    from scemos_jax.synth.texts import OBJECT_NAMES

    def names_object(text, label):
        return any(re.search(rf"\b{n}\b", text) for n in OBJECT_NAMES[label])

    shared = 0
    for s in world.sequences:
        furniture = [o for o in world.scene_meta(s.scene).objects if o.label not in ("floor", "wall")]
        for t in s.texts:
            if t.target is None:
                continue
            obj = next(o for o in furniture if o.name == t.target)
            if names_object(t.text, obj.label) and sum(o.label == obj.label for o in furniture) > 1:
                shared += 1
                assert obj.color_name in t.text, (s.id, t.text, obj.name)
    assert shared >= 3

    small = WorldConfig(num_scenes=4, sequences_per_scene=2, seconds=(10.0, 14.0))
    a = build_world(tmp_path / "a", small, seed=5, progress=False)
    b = build_world(tmp_path / "b", dataclasses.replace(small, distinct_texts=False), seed=5, progress=False)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert all(a.scene_meta(s.id) == b.scene_meta(s.id) for s in a.scenes)
    added = 0
    for sa, sb in zip(a.sequences, b.sequences, strict=True):
        assert [(t.start, t.end, t.target) for t in sa.texts] == [(t.start, t.end, t.target) for t in sb.texts]
        for ta, tb in zip(sa.texts, sb.texts):
            if ta.text != tb.text:
                colour = a.scene_meta(sa.scene).object(ta.target).color_name
                assert ta.text.replace(f"{colour} ", "", 1) == tb.text, (ta.text, tb.text)
                added += 1
    assert added >= 1
