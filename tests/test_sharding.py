"""Data parallelism on 4 fake CPU devices (conftest): batch split, state replicated, same training as 1 device."""

import jax
import numpy as np
import pytest
from helpers import write_walk_dataset
from jax.sharding import PartitionSpec as P
from tiny_stage import TinyStage, persistent_compile_cache, tiny_context

from scemos_jax.data.windows import WindowLoader
from scemos_jax.training.loop import LOG_DIR, train
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.sharding import (
    DATA_AXIS,
    MODEL_AXIS,
    bytes_per_device,
    leaf_spec,
    make_mesh,
    replicate,
    shard_batch,
)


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


def test_fsdp_mesh_shards_the_state_and_trains_like_data_parallel(tmp_path):
    """A ("data", "model") mesh of 2 x 2 fake devices: every state array with an axis divisible by 2 is split over
    "model" (each device holds about half the state), the batch over all four devices, and the run gives the
    losses and parameters of pure data parallelism over the same four devices."""
    ds = write_walk_dataset(tmp_path / "ds")
    runs = {}
    for name, mesh in (("dp", make_mesh()), ("fsdp", make_mesh(model=2))):
        res = train(
            TinyStage(), workdir=tmp_path / name, loader=WindowLoader(ds, "train", 8, seed=1),
            context=tiny_context(), total_steps=4, key=jax.random.key(0), log_every=1, ckpt_every=2,
            mesh=mesh, progress=False,
        )  # fmt: skip
        runs[name] = (res.state, [r["train/loss"] for r in read_metrics(tmp_path / name / LOG_DIR)])
    (dp, l_dp), (fsdp, l_fsdp) = runs["dp"], runs["fsdp"]
    np.testing.assert_allclose(l_fsdp, l_dp, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(dp), jax.tree.leaves(fsdp)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    # placement: the kernels are split over "model", scalars (the step) replicated
    mesh = make_mesh(model=2)
    assert mesh.axis_names == (DATA_AXIS, MODEL_AXIS) and mesh.devices.shape == (2, 2)
    for leaf in jax.tree.leaves(fsdp.params):
        spec = leaf.sharding.spec
        assert (MODEL_AXIS in tuple(spec)) == any(d % 2 == 0 for d in leaf.shape), (leaf.shape, spec)
    assert fsdp.step.sharding.is_fully_replicated
    mem_dp, mem_fsdp = bytes_per_device(dp), bytes_per_device(fsdp)
    assert set(mem_fsdp) == set(jax.devices())
    assert max(mem_fsdp.values()) < 0.6 * max(mem_dp.values())  # about half: the tiny model's odd-sized arrays stay
    # a checkpoint written FSDP-sharded resumes on the plain data-parallel mesh (and the run continues)
    res = train(
        TinyStage(), workdir=tmp_path / "fsdp", loader=WindowLoader(ds, "train", 8, seed=1), context=tiny_context(),
        total_steps=6, key=jax.random.key(0), log_every=1, ckpt_every=2, mesh=make_mesh(), progress=False,
    )  # fmt: skip
    assert res.step == 6 and all(x.sharding.is_fully_replicated for x in jax.tree.leaves(res.state.params))


def test_leaf_spec_and_mesh_errors():
    mesh = make_mesh(model=2)
    assert leaf_spec((16, 6), mesh) == P(MODEL_AXIS, None)  # the largest divisible axis
    assert leaf_spec((3, 8), mesh) == P(None, MODEL_AXIS)
    assert leaf_spec((3, 5), mesh) == P() and leaf_spec((), mesh) == P()
    assert leaf_spec((16, 6), make_mesh()) == P()  # no model axis: replicated
    with pytest.raises(ValueError, match=r"model axis \(3\) must divide the 4 devices"):
        make_mesh(model=3)


def test_loaders_split_every_batch_between_processes(tmp_path):
    """Process i of n loads rows [i B/n, (i+1) B/n) of each global batch; together they load one process's
    batches, and the position they save is the global one."""
    ds = write_walk_dataset(tmp_path / "ds")
    whole = WindowLoader(ds, "train", 8, seed=3)
    parts = [WindowLoader(ds, "train", 8, seed=3) for _ in range(2)]
    for i, p in enumerate(parts):
        p.set_process_shard(i, 2)
    for _ in range(2 * whole.batches_per_epoch):  # across an epoch boundary (reshuffled)
        w, a, b = next(whole), next(parts[0]), next(parts[1])
        assert a["features"].shape[0] == 4
        for k in w:
            np.testing.assert_array_equal(np.concatenate([a[k], b[k]]), w[k], err_msg=k)
    assert parts[0].state_dict() == parts[1].state_dict() == whole.state_dict()
    with pytest.raises(ValueError, match="not divisible by the 3 processes"):
        WindowLoader(ds, "train", 8).set_process_shard(0, 3)
