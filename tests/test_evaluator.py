"""The text-motion evaluator: its loss and masking on constructed cases, a tiny training run, its report and the
refusal of another dataset."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scemos_jax.config import ConfigError
from scemos_jax.data.segments import SegmentLoader, segment_features, segment_index
from scemos_jax.features.cache import prepare_text
from scemos_jax.features.encoders import make_text_encoder
from scemos_jax.models.evaluator import EvaluatorConfig, MotionEncoder, contrastive_loss
from scemos_jax.synth.world import WorldConfig, build_world
from scemos_jax.training.evaluator_run import (
    dataset_id,
    eval_evaluator_main,
    eval_path,
    load_evaluator,
    train_evaluator_main,
)

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

CONFIG = "experiments/evaluator/default.py:tiny"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluator")
    ds = build_world(root / "world", WorldConfig(num_scenes=3, sequences_per_scene=2, seconds=(12.0, 16.0)), seed=1,
                     progress=False)  # fmt: skip
    prepare_text(ds, make_text_encoder(None), progress=False)
    return root, ds


@pytest.fixture(scope="module")
def trained(world):
    root, ds = world
    workdir = root / "ev"
    over = [f"--config.data.path={ds.root}", "--config.train.steps=60", "--config.optim.lr=3e-3"]
    assert train_evaluator_main(CONFIG, workdir, over, progress=False) == 0
    return workdir


def test_contrastive_loss_on_constructed_embeddings():
    e = jnp.eye(4, dtype=jnp.float32)
    ids = jnp.arange(4)
    good, m = contrastive_loss(e, e, jnp.asarray(20.0), ids)
    bad, _ = contrastive_loss(e, e[::-1], jnp.asarray(20.0), ids)
    assert float(m["acc_motion_to_text"]) == 1.0 and float(good) < 1e-6 < float(bad)
    # two pairs sharing a text are not each other's negatives: a motion close to both texts is not penalised
    t = e.at[1].set(e[0])
    same, _ = contrastive_loss(t, t, jnp.asarray(20.0), jnp.asarray([0, 0, 2, 3]))
    other, _ = contrastive_loss(t, t, jnp.asarray(20.0), ids)
    assert float(same) < 1e-6 < float(other)
    # padding rows do not count
    noisy = e.at[3].set(e[0])
    padded, _ = contrastive_loss(noisy, e, jnp.asarray(20.0), ids, jnp.asarray([True, True, True, False]))
    assert float(padded) == pytest.approx(float(contrastive_loss(e[:3], e[:3], jnp.asarray(20.0), ids[:3])[0]),
                                          abs=1e-5)  # fmt: skip


def test_motion_embedding_ignores_padding_frames_and_length():
    cfg = EvaluatorConfig(width=16, num_blocks=1, text_width=16, embed_dim=8, max_frames=96, dropout=0.0)
    enc = MotionEncoder(cfg)
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2, 96, 268)).astype(np.float32)
    frames = np.arange(96)[None] < np.array([[50], [96]])
    f[~frames] = 0.0
    params = enc.init(jax.random.key(0), f, frames)
    z = np.asarray(enc.apply(params, f, frames))
    np.testing.assert_allclose(np.linalg.norm(z, axis=-1), 1.0, atol=1e-5)
    g = f.copy()
    g[0, 60:] = 5.0  # garbage in the padding of motion 0
    np.testing.assert_allclose(enc.apply(params, g, frames), z, atol=1e-6)
    longer = np.concatenate([f, np.zeros_like(f)], axis=1)  # the same motions in a longer array
    lf = np.concatenate([frames, np.zeros_like(frames)], axis=1)
    np.testing.assert_allclose(enc.apply(params, longer, lf), z, atol=1e-5)
    h = f.copy()
    h[0, 10] += 1.0  # a real frame changes the embedding
    assert np.abs(np.asarray(enc.apply(params, h, frames))[0] - z[0]).max() > 1e-4


def test_segments_are_the_annotations_cropped_and_canonical(world):
    _, ds = world
    segs = segment_index(ds, "train")
    assert len(segs) == sum(len(ds.sequences[i].texts) for i in ds.split_sequences("train"))
    f, m = segment_features(ds, segs[:8], None, 96)
    lengths = np.minimum(segs[:8, 2] - segs[:8, 1], 96)
    np.testing.assert_array_equal(m.sum(1), lengths)
    np.testing.assert_allclose(f[:, 0, [0, 2]], 0.0, atol=1e-6)  # zero first displacement: canonical start
    assert np.all(f[~m] == 0.0)
    loader = SegmentLoader(ds, "train", 4, seed=3, max_frames=96)
    a = [next(loader) for _ in range(3)]
    state = loader.state_dict()
    b = next(loader)
    again = SegmentLoader(ds, "train", 4, seed=3, max_frames=96)
    again.load_state_dict(state)
    np.testing.assert_array_equal(next(again)["features"], b["features"])  # crops too are resumed exactly
    assert a[0]["features"].shape == (4, 96, 268) and a[0]["frames"].dtype == bool


def test_tiny_training_learns_and_reports(trained, world):
    _, ds = world
    recs = [json.loads(line) for line in (trained / "logs" / "metrics.jsonl").read_text().splitlines()]
    assert recs[-1]["train/loss"] < recs[0]["train/loss"]
    line = eval_evaluator_main(trained, "train", progress=False)
    rep = json.loads(eval_path(trained, "train").read_text())
    assert "R-precision top-1" in line and rep["encoders"]["dataset"] == dataset_id(ds)
    rp = rep["metrics"]["r_precision"]
    pool = rp["pool_size"]["mean"]
    assert rp["top3"]["mean"] > 3.0 / pool + 0.1  # learned: well above chance on its training motions
    assert 0 <= rp["top1"]["mean"] <= rp["top2"]["mean"] <= rp["top3"]["mean"] <= 1
    assert rep["metrics"]["mm_dist"] > 0 and rep["metrics"]["diversity"]["mean"] > 0


def test_another_dataset_is_refused(trained, tmp_path):
    other = build_world(tmp_path / "other", WorldConfig(num_scenes=3, sequences_per_scene=1, seconds=(8.0, 10.0)),
                        seed=5, progress=False)  # fmt: skip
    prepare_text(other, make_text_encoder(None), progress=False)
    ev = load_evaluator(trained)
    with pytest.raises(ConfigError, match="the evaluator was trained on the dataset"):
        ev.check_dataset(other, "the run X")
    with pytest.raises(ConfigError, match="another dataset or other text features"):
        load_evaluator(trained, dataset=other)
