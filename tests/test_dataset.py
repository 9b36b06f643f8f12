"""The on-disk dataset: round trip, validation errors that name the file and field, atomic writes."""

import json
import os

import numpy as np
import pytest
from helpers import floor_scene, gait, write_walk_dataset

from scemos_jax.data.format import FORMAT_VERSION, DatasetError, DatasetWriter, dataset_summary, load_dataset
from scemos_jax.data.windows import compute_normalizer
from scemos_jax.motion import foot_contacts


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "walks"
    write_walk_dataset(path)
    return path


def test_round_trip(ds_path, tmp_path):
    ds = load_dataset(ds_path)
    assert ds.index["format_version"] == FORMAT_VERSION and ds.fps == 20
    assert [s.split for s in ds.sequences] == ["train"] * 2 + ["val"] * 2 + ["test"] * 2
    assert ds.num_frames == 6 * 200
    _pos, q = gait(200, seed=1)
    arr = ds.sequence_arrays(3)
    assert arr["positions"].shape == (200, 22, 3) and arr["rotations"].shape == (200, 22, 4)
    np.testing.assert_array_equal(arr["translation"], arr["positions"][:, 0])
    # sequence 3 is the second of the val scene: built with seed=1, so its joint rotations are gait(seed=1)'s
    np.testing.assert_allclose(arr["rotations"][:, 1:], q[:, 1:], atol=0)  # the root yaw is random
    assert ds.sequences[0].texts[1].text == "keep walking" and ds.sequences[0].texts[1].start == 100
    assert ds.scene_meta("s_val").floor_max == (4.0, 4.0)
    assert ds.scene_mesh_path("s_val").exists()
    # statistics are those of the train split only
    norm = compute_normalizer(ds)
    np.testing.assert_allclose(ds.normalizer.mean, norm.mean, atol=1e-6)
    summary = dataset_summary(ds)
    assert summary["train"]["sequences"] == 2 and summary["train"]["windows"] == 2 * 7
    assert summary["test"]["hours"] == pytest.approx(400 / 20 / 3600, abs=1e-4)


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize(
    "mutate, file, words",
    [
        (lambda d: d.pop("sequences"), "dataset.json", "missing field 'sequences'"),
        (lambda d: d.__setitem__("format_version", 99), "dataset.json", "'format_version' is 99"),
        (lambda d: d["sequences"][1].__setitem__("offset", 7), "dataset.json", "sequences[1].offset"),
        (lambda d: d["sequences"][0]["texts"].append([150, 250, "x"]), "dataset.json", "sequences[0].texts[2]"),
        (lambda d: d["sequences"][0]["texts"][0].update(interaction="dance"), "dataset.json", "texts[0].interaction"),
        (lambda d: d["sequences"][0]["texts"][0].update(target="nope"), "dataset.json", "texts[0].target' names"),
        (lambda d: d["sequences"][0]["texts"][0].update(goal=[1, 2]), "dataset.json", "unknown keys ['goal']"),
        (lambda d: d["sequences"][0]["texts"][0].pop("text"), "dataset.json", "sequences[0].texts[0].text"),
        (lambda d: d["sequences"][0].__setitem__("scene", "nope"), "dataset.json", "unknown scene 'nope'"),
        (lambda d: d["scenes"][0].__setitem__("split", "dev"), "dataset.json", "scenes[0].split"),
    ],
)
def test_index_errors_name_file_and_field(ds_path, tmp_path, mutate, file, words):
    bad = _copy(ds_path, tmp_path / "bad")
    index = json.loads((bad / "dataset.json").read_text())
    mutate(index)
    (bad / "dataset.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError) as e:
        load_dataset(bad)
    assert str(bad / file) in str(e.value) and words in str(e.value)


def test_array_errors(ds_path, tmp_path):
    bad = _copy(ds_path, tmp_path / "bad")
    pos = np.load(bad / "arrays" / "positions.npy")
    np.save(bad / "arrays" / "positions.npy", pos[:-1])
    with pytest.raises(DatasetError, match=r"positions\.npy: expected float32"):
        load_dataset(bad)
    pos[333, 4, 1] = np.nan
    np.save(bad / "arrays" / "positions.npy", pos)
    with pytest.raises(DatasetError, match=r"positions\.npy: non-finite values \(first at frame 333\)"):
        load_dataset(bad)
    pos[333, 4, 1] = 0.5
    np.save(bad / "arrays" / "positions.npy", pos)
    os.remove(bad / "arrays" / "contacts.npy")
    with pytest.raises(DatasetError, match=r"contacts\.npy: array file missing"):
        load_dataset(bad)
    with pytest.raises(DatasetError, match="dataset folder not found"):
        load_dataset(tmp_path / "nowhere")


def test_scene_meta_errors(ds_path, tmp_path):
    bad = _copy(ds_path, tmp_path / "bad")
    meta = bad / "scenes" / "s_val.json"
    d = json.loads(meta.read_text())
    d["floor_min"] = [1.0]
    meta.write_text(json.dumps(d))
    with pytest.raises(DatasetError, match=r"s_val\.json: field 'floor_min' must be 2 finite numbers"):
        load_dataset(bad)


def test_failed_write_keeps_previous_dataset(ds_path, tmp_path):
    target = _copy(ds_path, tmp_path / "keep")
    before = (target / "dataset.json").read_bytes()
    w = DatasetWriter(target, name="x", source="test", overwrite=True)
    meta, mesh = floor_scene("only_val")
    w.add_scene(meta, mesh, "val")  # no train split: statistics cannot be computed, the write fails
    pos, q = gait(100)
    w.add_sequence("a", scene="only_val", split="val", positions=pos, rotations=q, contacts=foot_contacts(pos))
    with pytest.raises(DatasetError, match="train split has no 80-frame window"):
        w.finish()
    assert (target / "dataset.json").read_bytes() == before
    assert load_dataset(target).num_frames == 1200
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".keep")]  # no temporary folder left
    with pytest.raises(FileExistsError):
        DatasetWriter(target, name="x", source="test").finish()


def test_version_1_annotations_are_read_without_targets(ds_path, tmp_path):
    old = _copy(ds_path, tmp_path / "v1")
    index = json.loads((old / "dataset.json").read_text())
    index["format_version"] = 1
    for seq in index["sequences"]:
        seq["texts"] = [[t["start"], t["end"], t["text"]] for t in seq["texts"]]
    (old / "dataset.json").write_text(json.dumps(index))
    ds, new = load_dataset(old), load_dataset(ds_path)
    assert [s.texts for s in ds.sequences] == [s.texts for s in new.sequences]  # the fixture has no targets
    assert all(t.target is None and t.interaction is None for s in ds.sequences for t in s.texts)
    index["sequences"][0]["texts"][0] = {"start": 0, "end": 5, "text": "x"}  # a v2 entry in a v1 file
    (old / "dataset.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError, match=r"texts\[0\]' must be \[start, end, text\] \(format version 1\)"):
        load_dataset(old)
