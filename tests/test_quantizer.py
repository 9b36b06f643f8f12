"""EMA vector quantiser: nearest code, EMA update, dead-code reset, first-batch init, straight-through."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scemos_jax.models.quantizer import VectorQuantizer

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)


def make(k=4, d=2, **kw):
    vq = VectorQuantizer(k, d, **kw)
    variables = vq.init({"params": jax.random.key(0)}, jnp.zeros((3, d), jnp.float32))
    return vq, variables


def with_state(variables, **arrays):
    vq_state = dict(variables["vq"])
    for name, value in arrays.items():
        vq_state[name] = jnp.asarray(value)
    return {"vq": vq_state}


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("train",))
def _apply(vq, variables, z, key, mask, train):
    return vq.apply(variables, z, train, mask, rngs={"vq_reset": key}, mutable=["vq"])


def run(vq, variables, z, train=True, key=1, mask=None):
    return _apply(vq, variables, jnp.asarray(z, jnp.float32), jax.random.key(key), mask, train=train)


def test_state_layout_in_vq_collection():
    _, variables = make(k=5, d=3)
    assert set(variables) == {"vq"}
    s = variables["vq"]
    assert s["codebook"].shape == (5, 3) and s["ema_count"].shape == (5,) and s["ema_sum"].shape == (5, 3)
    assert s["initialized"].dtype == jnp.bool_ and not bool(s["initialized"])


def test_nearest_code_matches_brute_force():
    rng = np.random.default_rng(0)
    k, d = 16, 8
    vq, variables = make(k, d)
    codebook = rng.normal(size=(k, d)).astype(np.float32)
    z = rng.normal(size=(5, 7, d)).astype(np.float32)
    variables = with_state(variables, codebook=codebook, initialized=True)
    (z_q, aux), _ = run(vq, variables, z, train=False)
    brute = np.argmin(((z[..., None, :] - codebook) ** 2).sum(-1), axis=-1)
    np.testing.assert_array_equal(np.asarray(aux["indices"]), brute)
    np.testing.assert_allclose(np.asarray(z_q), codebook[brute], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(vq.apply(variables, jnp.asarray(z), method="encode")), brute)
    np.testing.assert_allclose(np.asarray(vq.apply(variables, jnp.asarray(brute), method="lookup")), codebook[brute])
    np.testing.assert_allclose(float(aux["commitment"]), 0.1 * np.mean((codebook[brute] - z) ** 2), rtol=1e-5)


def test_ema_update_matches_hand_computation():
    decay = 0.9
    vq, variables = make(k=3, d=2, decay=decay, reset_threshold=0.0)
    codebook = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], np.float32)
    count = np.array([2.0, 3.0, 4.0], np.float32)
    variables = with_state(variables, codebook=codebook, ema_count=count, ema_sum=codebook * count[:, None],
                           initialized=True)  # fmt: skip
    z = np.array([[1.0, 0.0], [0.0, 1.0], [9.0, 1.0], [11.0, -1.0]], np.float32)  # codes 0, 0, 1, 1
    (_, aux), new = run(vq, variables, z)
    np.testing.assert_array_equal(np.asarray(aux["indices"]), [0, 0, 1, 1])
    n = np.array([2.0, 2.0, 0.0])
    sums = np.array([[1.0, 1.0], [20.0, 0.0], [0.0, 0.0]])
    exp_count = decay * count + (1 - decay) * n
    exp_sum = decay * codebook * count[:, None] + (1 - decay) * sums
    s = new["vq"]
    np.testing.assert_allclose(np.asarray(s["ema_count"]), exp_count, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s["ema_sum"]), exp_sum, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s["codebook"]), exp_sum / exp_count[:, None], rtol=1e-6, atol=1e-6)
    assert int(aux["num_reset"]) == 0
    # usage and perplexity of this batch: two of three codes, half each
    assert float(aux["usage"]) == pytest.approx(2 / 3)
    assert float(aux["perplexity"]) == pytest.approx(2.0, rel=1e-5)


def test_dead_code_is_reset_to_a_batch_vector():
    vq, variables = make(k=4, d=2, decay=0.99, reset_threshold=0.5)
    codebook = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [100.0, 100.0]], np.float32)
    count = np.array([5.0, 5.0, 5.0, 0.1], np.float32)  # code 3 is far from the data and nearly unused
    variables = with_state(variables, codebook=codebook, ema_count=count, ema_sum=codebook * count[:, None],
                           initialized=True)  # fmt: skip
    z = np.random.default_rng(1).normal(scale=0.3, size=(6, 2)).astype(np.float32)
    (_, aux), new = run(vq, variables, z)
    assert int(aux["num_reset"]) == 1
    cb = np.asarray(new["vq"]["codebook"])
    assert np.min(np.abs(z - cb[3]).sum(-1)) < 1e-6  # code 3 is now one of the batch vectors
    assert float(new["vq"]["ema_count"][3]) == 1.0
    np.testing.assert_allclose(np.asarray(new["vq"]["ema_sum"][3]), cb[3])
    # the live codes followed the EMA rule, not the reset
    assert np.all(np.abs(cb[:3]) < 2.0)
    # the choice is a function of the key: the same key gives the same codebook
    (_, _), again = run(vq, variables, z, key=1)
    np.testing.assert_array_equal(np.asarray(again["vq"]["codebook"]), cb)


def test_first_batch_initialisation_copies_batch_vectors():
    k, d = 6, 3
    vq, variables = make(k=k, d=d, reset_threshold=0.0)
    z = np.random.default_rng(2).normal(size=(k, d)).astype(np.float32) * 5.0  # distinct vectors, M == K
    (_, aux), new = run(vq, variables, z)
    cb = np.asarray(new["vq"]["codebook"])
    assert bool(new["vq"]["initialized"])
    # every code is a batch vector and every batch vector a code (a permutation: chosen without replacement)
    match = np.abs(cb[:, None, :] - z[None, :, :]).sum(-1) < 1e-5
    assert match.sum(axis=1).tolist() == [1] * k and match.sum(axis=0).tolist() == [1] * k
    assert float(aux["commitment"]) < 1e-10  # quantised with the initialised codebook: exact matches
    # a second call does not re-initialise: the codebook only moves by the EMA
    (_, _), newer = run(vq, new, z + 0.1, key=7)
    np.testing.assert_allclose(np.asarray(newer["vq"]["codebook"]), cb + 0.01 * 0.1, atol=1e-5)  # EMA, decay 0.99


def test_straight_through_gradient():
    rng = np.random.default_rng(3)
    k, d = 8, 4
    vq, variables = make(k, d)
    codebook = rng.normal(size=(k, d)).astype(np.float32)
    variables = with_state(variables, codebook=codebook, initialized=True)
    z = jnp.asarray(rng.normal(size=(5, d)), jnp.float32)
    a = jnp.asarray(rng.normal(size=(5, d)), jnp.float32)

    def task_loss(z):
        (z_q, _), _ = run(vq, variables, z)
        return jnp.sum(a * z_q) + jnp.sum(z_q**2)

    def commit(z):
        (_, aux), _ = run(vq, variables, z)
        return aux["commitment"]

    (z_q, _), _ = run(vq, variables, z, train=False)
    # d loss / d z equals d loss / d z_q (evaluated at z_q): the quantiser passes gradients straight through
    np.testing.assert_allclose(np.asarray(jax.grad(task_loss)(z)), np.asarray(a + 2 * z_q), rtol=1e-5, atol=1e-6)
    # the commitment term pulls z towards its (frozen) code: 2 beta (z - q) / (M D)
    q = codebook[np.asarray(vq.apply(variables, z, method="encode"))]
    np.testing.assert_allclose(np.asarray(jax.grad(commit)(z)), 2 * 0.1 * (np.asarray(z) - q) / z.size, rtol=1e-5)


def test_no_state_update_when_not_training():
    vq, variables = make(k=4, d=2)
    z = np.random.default_rng(4).normal(size=(10, 2)).astype(np.float32)
    (_, aux), new = run(vq, variables, z, train=False)
    for name in variables["vq"]:
        np.testing.assert_array_equal(np.asarray(new["vq"][name]), np.asarray(variables["vq"][name]))
    assert int(aux["num_reset"]) == 0
    # and applying without mutable works at evaluation (nothing is written)
    vq.apply(variables, jnp.asarray(z), False)


def test_mask_excludes_padding_from_statistics():
    vq, variables = make(k=3, d=2, decay=0.9, reset_threshold=0.0)
    codebook = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], np.float32)
    count = np.ones(3, np.float32)
    variables = with_state(variables, codebook=codebook, ema_count=count, ema_sum=codebook, initialized=True)
    z = np.array([[1.0, 0.0], [9.0, 0.0], [0.0, 50.0]], np.float32)
    (_, aux_m), masked = run(vq, variables, z, mask=np.array([True, True, False]))
    (_, aux_v), valid = run(vq, variables, z[:2])
    for name in ("codebook", "ema_count", "ema_sum"):
        np.testing.assert_allclose(np.asarray(masked["vq"][name]), np.asarray(valid["vq"][name]), rtol=1e-6)
    assert float(aux_m["commitment"]) == pytest.approx(float(aux_v["commitment"]), rel=1e-6)


def test_axis_name_statistics_equal_the_global_batch():
    """Under a named axis (vmap here, shard_map/pmap on devices) the EMA state equals the global-batch one."""
    k, d = 8, 3
    rng = np.random.default_rng(5)
    z = rng.normal(size=(2, 6, d)).astype(np.float32)  # 2 "devices" x 6 vectors
    vq_g, variables = make(k, d, reset_threshold=1.0)
    vq_d = VectorQuantizer(k, d, reset_threshold=1.0, axis_name="dev")
    key = jax.random.key(3)
    state = variables
    for _ in range(2):  # the first call initialises from the gathered batch, the second is an EMA step
        (_, aux_g), new_g = vq_g.apply(state, jnp.asarray(z.reshape(-1, d)), True, rngs={"vq_reset": key},
                                       mutable=["vq"])  # fmt: skip

        def shard(zs, state=state):
            return vq_d.apply(state, zs, True, rngs={"vq_reset": key}, mutable=["vq"])

        (_, aux_d), new_d = jax.vmap(shard, axis_name="dev")(jnp.asarray(z))
        for name in ("codebook", "ema_count", "ema_sum"):
            per_dev = np.asarray(new_d["vq"][name])
            np.testing.assert_allclose(per_dev[0], per_dev[1])
            np.testing.assert_allclose(per_dev[0], np.asarray(new_g["vq"][name]), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(aux_d["indices"]).reshape(-1), np.asarray(aux_g["indices"]))
        assert float(aux_d["perplexity"][0]) == pytest.approx(float(aux_g["perplexity"]), rel=1e-5)
        assert int(aux_d["num_reset"][0]) == int(aux_g["num_reset"])
        state = new_g
