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


@pytest.mark.parametrize("kernel,dilation", [(1, 1), (3, 1), (3, 2), (5, 1)])
def test_few_row_convolution_equals_the_convolution(kernel, dilation):
    """few_row_conv gives lax.conv_general_dilated's values for Conv1D's streaming call (unpadded, stride 1) at
    any number of output frames, as per-frame products exactly when batch x frames <= FEW_ROWS on CPU, and is
    the convolution itself for padded or strided calls."""
    rng = np.random.default_rng(kernel * 10 + dilation)
    span = (kernel - 1) * dilation
    for batch, frames in ((1, 1), (1, 2), (2, 2), (1, 4), (1, 5), (3, 4)):
        x = jnp.asarray(rng.normal(size=(batch, frames + span, 6)).astype(np.float32))
        kw = dict(features=7, kernel_size=(kernel,), kernel_dilation=(dilation,), padding="VALID")
        plain, few = nn.Conv(**kw), nn.Conv(**kw, conv_general_dilated=layers.few_row_conv)
        params = plain.init(jax.random.key(0), x)
        want, got = plain.apply(params, x), few.apply(params, x)
        assert got.shape == want.shape == (batch, frames, 7)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
        eqns = [e.primitive.name for e in jax.make_jaxpr(few.apply)(params, x).jaxpr.eqns]
        as_products = jax.default_backend() == "cpu" and batch * frames <= layers.FEW_ROWS
        assert ("conv_general_dilated" in eqns) != as_products
        assert eqns.count("dot_general") == (batch * frames if as_products else 0)  # one per output frame
    x = jnp.asarray(rng.normal(size=(1, 3, 6)).astype(np.float32))
    for kw in (dict(padding="SAME"), dict(padding="VALID", strides=(2,))):
        few = nn.Conv(7, (kernel,), kernel_dilation=(dilation,), conv_general_dilated=layers.few_row_conv, **kw)
        params = few.init(jax.random.key(0), x)
        assert "conv_general_dilated" in [e.primitive.name for e in jax.make_jaxpr(few.apply)(params, x).jaxpr.eqns]


def test_few_row_convolution_takes_lax_arguments_as_lax_does():
    """Called as lax.conv_general_dilated is (a string layout, no dimension numbers object), few_row_conv gives
    its result (the plain path)."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(1, 3, 4)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(3, 4, 5)).astype(np.float32))
    spec = ("NWC", "WIO", "NWC")
    want = jax.lax.conv_general_dilated(x, w, (1,), "VALID", dimension_numbers=spec)
    got = layers.few_row_conv(x, w, (1,), "VALID", dimension_numbers=spec)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
