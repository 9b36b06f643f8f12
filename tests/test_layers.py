"""The shared layers' product for few rows (scemos_jax/models/layers.py: few_row_dot_general)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scemos_jax.models import layers
from scemos_jax.models.layers import few_row_dot_general


def _dots(fn, *args):
    """The dot_general equations of fn's jaxpr: a list of (lhs shape, rhs shape)."""
    eqns = jax.make_jaxpr(fn)(*args).jaxpr.eqns
    return [(e.invars[0].aval.shape, e.invars[1].aval.shape) for e in eqns if e.primitive.name == "dot_general"]


@pytest.mark.parametrize("rows", [1, 2, 3, 4, 5, 9])
def test_few_row_products_equal_the_matrix_product(rows):
    """Dense (one contracted axis) and DenseGeneral (two, to several output axes) with few_row_dot_general give
    lax.dot_general's values for any number of rows, and run as one-row products exactly when 2 <= rows <=
    FEW_ROWS on CPU (a decoding step's [B, 1, W] input has B rows)."""
    rng = np.random.default_rng(rows)
    x = jnp.asarray(rng.normal(size=(rows, 1, 2, 16)).astype(np.float32))
    dense = dict(features=24)
    general = dict(features=(2, 5), axis=(-2, -1))
    for make, kw, n_rows in ((nn.Dense, dense, 2 * rows), (nn.DenseGeneral, general, rows)):
        plain, few = make(**kw), make(**kw, dot_general=few_row_dot_general)
        params = plain.init(jax.random.key(0), x)
        want, got = plain.apply(params, x), few.apply(params, x)
        assert got.shape == want.shape
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
        dots = _dots(few.apply, params, x)
        if jax.default_backend() == "cpu" and 2 <= n_rows <= layers.FEW_ROWS:
            assert len(dots) == n_rows and all(lhs[0] == 1 for lhs, _ in dots)
        else:
            assert len(dots) == 1


def test_few_row_products_keep_each_row_independent_of_the_others():
    """Row by row, a row's result is its one-row product whatever shares the call; batch dimensions and
    contractions over leading axes are lax.dot_general itself."""
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(64, 32)).astype(np.float32))
    x = jnp.asarray(rng.normal(size=(2, 64)).astype(np.float32))
    numbers = (((1,), (0,)), ((), ()))
    both = few_row_dot_general(x, w, numbers)
    for i in range(2):
        one = few_row_dot_general(x[i : i + 1], w, numbers)
        np.testing.assert_array_equal(np.asarray(both[i : i + 1]), np.asarray(one))
    batched = (((2,), (1,)), ((0,), (0,)))
    a = jnp.asarray(rng.normal(size=(2, 3, 8)).astype(np.float32))
    b = jnp.asarray(rng.normal(size=(2, 8, 5)).astype(np.float32))
    assert len(_dots(lambda a, b: few_row_dot_general(a, b, batched), a, b)) == 1
    want = jnp.einsum("bik,bkj->bij", a, b)
    np.testing.assert_allclose(np.asarray(few_row_dot_general(a, b, batched)), np.asarray(want), rtol=1e-5, atol=1e-5)
    leading = (((0,), (0,)), ((), ()))
    assert len(_dots(lambda a, b: few_row_dot_general(a, b, leading), x, x)) == 1
