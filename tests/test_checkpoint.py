"""Orbax checkpoints of the TrainState: exact round trip across device counts, meta, retention, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from scemos_jax.training.checkpoint import Checkpointer, CheckpointError, abstract_like
from scemos_jax.training.sharding import make_mesh, replicate, replicated_sharding
from scemos_jax.training.state import TrainState


def make_state(seed=0, ema=True):
    k1, k2 = jax.random.split(jax.random.key(seed))
    params = {"dense": {"kernel": jax.random.normal(k1, (5, 3)), "bias": jnp.zeros(3)}, "scale": jnp.ones(())}
    model_state = {
        "vq": {
            "codebook": jax.random.normal(k2, (8, 3)),
            "counts": jnp.arange(8, dtype=jnp.int32),
            "initialised": jnp.asarray(True),
        }
    }
    state = TrainState.create(params, optax.adamw(1e-3), model_state=model_state, ema=ema)
    grads = jax.tree.map(jnp.ones_like, params)
    with jax.numpy_dtype_promotion("standard"):  # optax's bias correction mixes float and int32
        for _ in range(2):
            state = state.apply_gradients(grads, ema_decay=0.5)
    return state


def leaves(state):
    return [
        np.asarray(x)
        for x in jax.tree.leaves((state.step, state.params, state.model_state, state.opt_state, state.ema_params))
    ]


def test_round_trip_is_exact_across_device_counts(tmp_path):
    mesh4, mesh1 = make_mesh(), make_mesh(jax.devices()[:1])
    assert mesh4.size == 4
    state = replicate(make_state(), mesh4)
    meta = {"data": {"epoch": 2, "step": 5}, "stage": "tokenizer", "config": {"train": {"steps": 9}}, "best": None}
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(2, state, meta)
    # restore onto one device, into the tree of a freshly built state (other values, same layout)
    fresh = make_state(seed=1)
    abstract = abstract_like(fresh, replicated_sharding(mesh1))
    restored, got_meta = Checkpointer(tmp_path).restore(abstract)
    assert got_meta == meta
    assert type(restored) is TrainState and restored.tx is fresh.tx
    assert jax.tree.structure(restored) == jax.tree.structure(fresh)
    for a, b in zip(leaves(state), leaves(restored)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert int(restored.step) == 2 and bool(restored.model_state["vq"]["initialised"])
    for x in jax.tree.leaves(restored):
        assert x.sharding.device_set == {jax.devices()[0]}
    # and back onto 4 devices
    restored4, _ = Checkpointer(tmp_path).restore(abstract_like(fresh, replicated_sharding(mesh4)))
    assert all(len(x.sharding.device_set) == 4 for x in jax.tree.leaves(restored4))
    np.testing.assert_array_equal(
        np.asarray(restored4.params["dense"]["kernel"]), np.asarray(state.params["dense"]["kernel"])
    )


def test_abstract_from_eval_shape_and_no_ema(tmp_path):
    # the loop restores into jax.eval_shape of the stage's init: no arrays are built for the template
    state = make_state(ema=False)
    ckpt = Checkpointer(tmp_path)
    ckpt.save(7, state, {"step": 7})
    abstract = jax.eval_shape(lambda: make_state(seed=3, ema=False))
    restored, meta = ckpt.restore(abstract_like(abstract, replicated_sharding(make_mesh())))
    assert restored.ema_params is None and meta == {"step": 7}
    for a, b in zip(leaves(state), leaves(restored)):
        np.testing.assert_array_equal(a, b)


def test_latest_retention_meta_and_errors(tmp_path):
    ckpt = Checkpointer(tmp_path, max_to_keep=2)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        ckpt.restore_meta()
    assert ckpt.latest_step() is None
    state = make_state()
    for step in (1, 2, 3):
        ckpt.save(step, state.replace(step=jnp.asarray(step, jnp.int32)), {"step": step})
    ckpt.wait()
    assert ckpt.all_steps() == [2, 3] and ckpt.latest_step() == 3
    assert ckpt.restore_meta() == {"step": 3} and ckpt.restore_meta(2) == {"step": 2}
    with pytest.raises(CheckpointError, match="already saved"):
        ckpt.save(3, state, {})
    with pytest.raises(CheckpointError, match="no checkpoint at step 1"):
        ckpt.restore_meta(1)
    # a model of another width: the error names the folder and the step
    other = TrainState.create({"dense": {"kernel": jnp.zeros((5, 4)), "bias": jnp.zeros(4)}, "scale": jnp.ones(())},
                              optax.adamw(1e-3), model_state=state.model_state, ema=True)  # fmt: skip
    with pytest.raises(CheckpointError, match=rf"{tmp_path}.*step 3"):
        ckpt.restore(abstract_like(other, replicated_sharding(make_mesh())))
    ckpt.close()


def test_layout_mismatch_lists_the_leaves(tmp_path):
    ckpt = Checkpointer(tmp_path)
    state = make_state()
    ckpt.save(1, state, {})
    ckpt.wait()
    layout = ckpt.layout()
    assert layout["params/dense/kernel"] == ((5, 3), "float32") and layout["step"] == ((), "int32")
    assert layout["model_state/vq/initialised"] == ((), "bool")
    other = state.replace(
        params={"dense": {"kernel": jnp.zeros((5, 4)), "bias": jnp.zeros(3)}, "extra": jnp.zeros(2)},
        model_state={"vq": {**state.model_state["vq"], "counts": jnp.zeros(8, jnp.float32)}},
    )
    with pytest.raises(CheckpointError) as info:
        ckpt.restore(abstract_like(other, replicated_sharding(make_mesh())))
    msg = str(info.value)
    assert "params/dense/kernel: float32[5, 3] in the checkpoint, float32[5, 4] in this run" in msg
    assert "params/extra: missing in the checkpoint" in msg
    assert "params/scale: in the checkpoint but not in this run's state" in msg
    assert "model_state/vq/counts: int32[8] in the checkpoint, float32[8] in this run" in msg
