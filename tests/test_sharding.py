"""Data parallelism on 4 fake CPU devices (conftest): batch split, state replicated, same training as 1 device."""

import jax
import numpy as np
import pytest
from helpers import write_walk_dataset
from tiny_stage import TinyStage, persistent_compile_cache, tiny_context

from scemos_jax.data.windows import WindowLoader
from scemos_jax.training.loop import LOG_DIR, train
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.sharding import DATA_AXIS, make_mesh, replicate, shard_batch


@pytest.fixture(scope="module", autouse=True)
def _compile_cache(tmp_path_factory):
    with persistent_compile_cache(tmp_path_factory.getbasetemp() / "jax_cache"):
        yield


def test_mesh_shard_and_replicate():
    assert len(jax.devices()) == 4
    mesh = make_mesh()
    assert mesh.axis_names == (DATA_AXIS,) and mesh.size == 4
    batch = {"x": np.arange(8 * 3, dtype=np.float32).reshape(8, 3), "mask": np.arange(8) < 6}
    dev = shard_batch(batch, mesh)
    for name, arr in dev.items():
        shards = sorted(arr.addressable_shards, key=lambda s: s.index[0].start)
        assert len(shards) == 4 and {s.device for s in shards} == set(jax.devices())
        for i, s in enumerate(shards):  # device i holds rows 2i, 2i+1
            np.testing.assert_array_equal(np.asarray(s.data), batch[name][2 * i : 2 * i + 2])
        np.testing.assert_array_equal(np.asarray(arr), batch[name])
    rep = replicate({"w": np.ones((3, 2), np.float32)}, mesh)["w"]
    assert len(rep.addressable_shards) == 4
    for s in rep.addressable_shards:
        assert s.data.shape == (3, 2)
    with pytest.raises(ValueError, match=r"\['x'\] has 6 rows, not divisible by the 4 devices"):
        shard_batch({"x": np.zeros((6, 3), np.float32)}, mesh)
    with pytest.raises(ValueError, match="scalar"):
        shard_batch({"x": np.zeros((), np.float32)}, mesh)


def test_four_devices_train_like_one(tmp_path):
    ds = write_walk_dataset(tmp_path / "ds")
    runs = {}
    for n in (1, 4):
        res = train(
            TinyStage(), workdir=tmp_path / f"run{n}", loader=WindowLoader(ds, "train", 8, seed=1),
            context=tiny_context(), total_steps=4, key=jax.random.key(0), log_every=1, ckpt_every=100,
            mesh=make_mesh(jax.devices()[:n]), progress=False,
        )  # fmt: skip
        losses = [r["train/loss"] for r in read_metrics(tmp_path / f"run{n}" / LOG_DIR)]
        runs[n] = (res.state, losses)
        assert all(len(x.sharding.device_set) == n for x in jax.tree.leaves(res.state.params))
    (s1, l1), (s4, l4) = runs[1], runs[4]
    assert len(l1) == 4
    np.testing.assert_allclose(l4, l1, rtol=1e-5)
    assert l1[0] != l1[-1]  # it trained
    for a, b in zip(
        jax.tree.leaves((s1.params, s1.opt_state, s1.model_state)),
        jax.tree.leaves((s4.params, s4.opt_state, s4.model_state)),
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
