"""Windows and the input pipeline: content, fixed shapes, seeded order, exact resume."""

import numpy as np
import pytest
from helpers import write_walk_dataset

from scemos_jax import motion as M
from scemos_jax.data.format import DatasetError
from scemos_jax.data.windows import WindowLoader, window_features, window_index
from scemos_jax.rotations import quat_to_rot6d


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_walk_dataset(tmp_path_factory.mktemp("w") / "walks", per_scene=3, frames=230)


def test_index_and_text_choice(ds):
    w = window_index(ds, "train", 80, 25)
    # 3 sequences of 230 frames: starts 0, 25, ..., 150 -> 7 each
    assert w.shape == (21, 3) and list(w[:7, 1]) == [0, 25, 50, 75, 100, 125, 150]
    # texts: [0,115) "walk forward k", [115,230) "keep walking": window 25..105 -> first, 75..155 -> a tie
    # (40 frames each) -> the earlier, 100..180 -> second
    first = ds.text_index["walk forward 0"]
    keep = ds.text_index["keep walking"]
    assert w[1, 2] == first and w[3, 2] == first and w[4, 2] == keep
    assert len(window_index(ds, "train", 231, 10)) == 0


def test_window_content_matches_encode(ds):
    seq = ds.sequences[1]
    a = ds.sequence_arrays(1)
    feats, start = window_features(ds, np.array([[1, 40, 0]]))
    ref, ref_start = M.encode(
        a["positions"][40:120], quat_to_rot6d(a["rotations"][40:120]), a["contacts"][40:120].astype(np.float32),
        prev_positions=a["positions"][39],
    )  # fmt: skip
    np.testing.assert_allclose(feats[0], ref, atol=1e-6)
    np.testing.assert_allclose(start[0], ref_start, atol=1e-6)
    assert seq.length == 230
    np.testing.assert_allclose(M.decode_world_positions(feats[0], start[0]), a["positions"][40:120], atol=1e-4)


def test_batches_fixed_shape_deterministic_and_resumable(ds):
    make = lambda seed: WindowLoader(ds, "train", 4, seed=seed, stride=25)  # noqa: E731
    a, b = make(7), make(7)
    batches_a = [next(a) for _ in range(12)]  # crosses an epoch boundary (21 windows // 4 = 5 per epoch)
    for x in batches_a:
        assert x["features"].shape == (4, 80, 268) and x["features"].dtype == np.float32
        assert x["start"].shape == (4, 3) and x["mask"].all()
    first = [next(b)["window"] for _ in range(12)]
    assert all((x["window"] == y).all() for x, y in zip(batches_a, first))
    assert not all((x["window"] == y).all() for x, y in zip(batches_a, [next(make(8))["window"]] * 12))
    # an epoch visits distinct windows; the next epoch is reshuffled
    ep0 = np.concatenate([x["window"] for x in batches_a[:5]])
    ep1 = np.concatenate([x["window"] for x in batches_a[5:10]])
    assert len(set(ep0)) == 20 and not np.array_equal(ep0, ep1)
    # save the position after 7 batches, restore into a fresh loader: identical continuation
    c = make(7)
    for _ in range(7):
        next(c)
    state = c.state_dict()
    d = make(7)
    d.load_state_dict(state)
    for x in batches_a[7:]:
        y = next(d)
        np.testing.assert_array_equal(x["window"], y["window"])
        np.testing.assert_array_equal(x["features"], y["features"])
    with pytest.raises(ValueError, match="batch_size"):
        WindowLoader(ds, "train", 3, seed=7, stride=25).load_state_dict(state)


def test_normalised_features_and_eval_padding(ds):
    ld = WindowLoader(ds, "val", 8, stride=25, shuffle=False, drop_remainder=False, repeat=False)
    batches = list(ld)
    assert len(batches) == 3  # 21 windows -> 8 + 8 + 5 (padded)
    assert batches[-1]["mask"].sum() == 5 and batches[-1]["features"].shape == (8, 80, 268)
    raw, _ = window_features(ds, ld.windows[:8])
    np.testing.assert_allclose(ds.normalizer.denormalize(batches[0]["features"]), raw, atol=1e-4)
    assert set(batches[0]["scene"]) == {ds.scene_index["s_val"]}
    with pytest.raises(DatasetError, match="fewer than one batch"):
        WindowLoader(ds, "val", 64)
