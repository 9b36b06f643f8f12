"""Shared 1D temporal layers (Flax linen): convolutions, ResNet blocks, down- and causal upsampling.

All layers take ``x [B, T, C]`` (time on axis -2, channels last). A *causal* layer's output at frame t depends
only on inputs at frames <= t: its convolutions pad on the left only. ``dtype`` is the computation dtype
(parameters stay float32); inputs are cast to it.

Streaming: the causal layers also run on a chunk of new frames at a time, given a ``state`` -- the last
``(k - 1) * dilation`` inputs of each causal convolution (zeros before the first chunk, which is exactly the
left zero padding of the whole-sequence call). They then return ``(output, new_state)``; chunk by chunk, the
outputs equal the whole-sequence call's (tests/test_tokenizer.py). ``state`` is a tuple with one array per
causal convolution, in call order; :func:`conv_state_shape` gives each one's shape. A streamed chunk has only a
few frames, and on CPU its convolutions of at most ``FEW_ROWS`` output frames run as per-frame products
(:func:`few_row_conv`), which XLA runs far faster than a convolution of so few frames.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.lax import ConvDimensionNumbers


class LayerNorm(nn.Module):
    """LayerNorm over the last axis, statistics in float32, output in ``dtype``.

    (flax's LayerNorm mixes bfloat16 and float32 implicitly, which strict dtype promotion rejects.)"""

    epsilon: float = 1e-6
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (d,), jnp.float32)
        x = x.astype(jnp.float32)
        mean = jnp.mean(x, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
        lead = (1,) * (x.ndim - 1)
        y = (x - mean) * jax.lax.rsqrt(var + self.epsilon) * scale.reshape(*lead, d) + bias.reshape(*lead, d)
        return y.astype(self.dtype)


class Conv1D(nn.Module):
    """1D convolution, stride 1, output length = input length.

    causal=False pads ``(k - 1) * dilation`` symmetrically (odd kernels), causal=True pads it all on the left.
    """

    features: int
    kernel_size: int = 3
    dilation: int = 1
    causal: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, state=None):  # [B, T, C] -> [B, T, features]
        """With ``state`` ([B, (k - 1) * dilation, C], causal only): returns (output, new state)."""
        pad = (self.kernel_size - 1) * self.dilation
        if state is not None:
            if not self.causal:
                raise ValueError("Conv1D: only a causal convolution streams (state given to a non-causal one)")
            xin = jnp.concatenate([state.astype(self.dtype), x.astype(self.dtype)], axis=-2)
            conv = nn.Conv(self.features, (self.kernel_size,), kernel_dilation=(self.dilation,), padding="VALID",
                           dtype=self.dtype, conv_general_dilated=few_row_conv)  # fmt: skip
            return conv(xin), xin[..., xin.shape[-2] - pad :, :]
        if self.causal:
            padding = ((pad, 0),)
        else:
            if pad % 2:
                raise ValueError(f"non-causal Conv1D needs an odd kernel for 'same' length, got {self.kernel_size}")
            padding = ((pad // 2, pad // 2),)
        return nn.Conv(
            self.features, (self.kernel_size,), kernel_dilation=(self.dilation,), padding=padding, dtype=self.dtype,
            conv_general_dilated=few_row_conv,  # a streamed chunk's 1 x 1 convolutions (kernel 1: no padding)
        )(x.astype(self.dtype))


class CausalConv1D(Conv1D):
    """:class:`Conv1D` with left padding only: output frame t sees input frames t - (k-1)·dilation .. t."""

    causal: bool = True


class ResBlock1D(nn.Module):
    """Pre-norm residual block: x + Conv_1(SiLU(LN(Conv_k,dilation(SiLU(LN(x)))))).

    LayerNorm normalises over channels per frame, so it never mixes frames and keeps a causal block causal.
    """

    width: int
    dilation: int = 1
    kernel_size: int = 3
    causal: bool = False
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool = False, state=None):  # [B, T, width] -> [B, T, width]
        """With ``state`` (causal blocks; the dilated convolution's): returns (output, new state)."""
        x = x.astype(self.dtype)
        h = nn.silu(LayerNorm(dtype=self.dtype)(x))
        conv = Conv1D(self.width, self.kernel_size, self.dilation, self.causal, self.dtype)
        h, new_state = (conv(h), None) if state is None else conv(h, state)
        h = nn.silu(LayerNorm(dtype=self.dtype)(h))
        h = nn.Dropout(self.dropout, deterministic=not train)(h)
        h = Conv1D(self.width, 1, dtype=self.dtype)(h)
        return x + h if state is None else (x + h, new_state)


class Downsample1D(nn.Module):
    """Stride-2 convolution (kernel 4, padding 1 each side): [B, T, C] -> [B, T/2, features] for even T.

    Not causal (output frame t sees input frames 2t-1 .. 2t+2); used by the motion encoder only.
    """

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        if x.shape[-2] % 2:
            raise ValueError(f"Downsample1D needs an even number of frames, got {x.shape[-2]}")
        return nn.Conv(self.features, (4,), strides=(2,), padding=((1, 1),), dtype=self.dtype)(x.astype(self.dtype))


class CausalUpsample1D(nn.Module):
    """Repeat every frame twice, then a causal convolution: [B, T, C] -> [B, 2T, features].

    Output frames 2t and 2t+1 depend only on input frames <= t.
    """

    features: int
    kernel_size: int = 3
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, state=None):
        """With ``state`` (its convolution's, at the output rate): returns (output, new state)."""
        x = jnp.repeat(x, 2, axis=-2)
        conv = CausalConv1D(self.features, self.kernel_size, dtype=self.dtype)
        return conv(x) if state is None else conv(x, state)


def conv_state_shape(batch: int, channels: int, kernel_size: int = 3, dilation: int = 1) -> tuple[int, int, int]:
    """Shape of a causal convolution's streaming state: its last ``(k - 1) * dilation`` input frames."""
    return (batch, (kernel_size - 1) * dilation, channels)


FEW_ROWS = 4  # products of at most this many rows run one row at a time on CPU (few_row_dot_general)


def few_row_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``lax.dot_general`` for layers whose input may have only a few rows (``nn.Dense(dot_general=...)``), as a
    KV-cached decoding step's has: on CPU, a product of 2 to ``FEW_ROWS`` rows runs as that many one-row products.

    XLA's CPU backend gives a product of a few rows the general matrix kernel, which runs the paper-size
    planner's 2-row token step (guidance: cond and uncond) at 7.2 ms; row by row, each row's product streams the
    weights once and the next row finds them in the cache, 6.2 ms (benchmarks/bench_planner.py --few-rows 1
    against the default). The products alone, row by row against the general kernel: 5.3 / 6.1 ms at 2 rows,
    8.0 / 10.4 ms at 4, but 14.2 / 11.5 ms at 8 (sampled candidates), hence the bound. Any other case (batch
    dimensions, a contraction that is not over the trailing axes, another backend, one row or more than
    ``FEW_ROWS``) is ``lax.dot_general`` itself. Row by row, a row's result does not depend on which other rows
    share the call.
    """
    (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = dimension_numbers
    n_free = lhs.ndim - len(lhs_contract)
    rows = math.prod(lhs.shape[:n_free])
    plain = (
        lhs_batch or rhs_batch or tuple(lhs_contract) != tuple(range(n_free, lhs.ndim))
        or not 2 <= rows <= FEW_ROWS or jax.default_backend() != "cpu"
    )  # fmt: skip
    if plain:
        return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision, preferred_element_type)
    flat = lhs.reshape(rows, 1, *lhs.shape[n_free:])
    numbers = ((tuple(range(1, lhs.ndim - n_free + 1)), tuple(rhs_contract)), ((), ()))
    out = jnp.concatenate(
        [jax.lax.dot_general(flat[i], rhs, numbers, precision, preferred_element_type) for i in range(rows)]
    )  # [rows, *rhs free]
    return out.reshape(*lhs.shape[:n_free], *out.shape[1:])


def few_row_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None, dimension_numbers=None,
                 feature_group_count=1, precision=None, preferred_element_type=None):  # fmt: skip
    """``lax.conv_general_dilated`` for :class:`Conv1D` (``nn.Conv(conv_general_dilated=...)``): a streaming
    chunk's convolution, whose output has at most ``FEW_ROWS`` frames in all (batch x time), runs on CPU as
    :func:`few_row_dot_general` of each output frame's input window with the kernel as a ``[k * C_in, C_out]``
    matrix. XLA's CPU convolution of so few frames reads the weights far below the memory's rate (the paper-size
    tokenizer's streaming decode spent most of its time in them). Only the 1D, stride-1, unpadded, ungrouped,
    channels-last case (what Conv1D streams, and its 1 x 1 convolutions) takes that path; any other call, more
    rows, or another backend is ``lax.conv_general_dilated`` itself.
    """
    k = rhs.shape[0]
    d = 1 if rhs_dilation is None else int(rhs_dilation[0])
    t_out = lhs.shape[1] - (k - 1) * d if lhs.ndim == 3 else 0
    unpadded = padding == "VALID" or (not isinstance(padding, str) and all(tuple(p) == (0, 0) for p in padding))
    simple = (
        lhs.ndim == 3 and tuple(window_strides) == (1,) and unpadded and feature_group_count == 1
        and (lhs_dilation is None or tuple(lhs_dilation) == (1,))
        and isinstance(dimension_numbers, ConvDimensionNumbers)  # flax's; a string spec takes the plain path
        and tuple(dimension_numbers.lhs_spec) == (0, 2, 1) and tuple(dimension_numbers.rhs_spec) == (2, 1, 0)
        and tuple(dimension_numbers.out_spec) == (0, 2, 1)
    )  # fmt: skip
    if not simple or not 1 <= lhs.shape[0] * t_out <= FEW_ROWS or jax.default_backend() != "cpu":
        return jax.lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                                            dimension_numbers, feature_group_count, precision=precision,
                                            preferred_element_type=preferred_element_type)  # fmt: skip
    windows = jnp.concatenate([lhs[:, j * d : j * d + t_out] for j in range(k)], axis=-1)  # [B, T_out, k * C_in]
    kernel = rhs.reshape(k * rhs.shape[1], rhs.shape[2])
    return few_row_dot_general(windows, kernel, (((2,), (0,)), ((), ())), precision, preferred_element_type)
