"""Shared 1D temporal layers (Flax linen): convolutions, ResNet blocks, down- and causal upsampling.

All layers take ``x [B, T, C]`` (time on axis -2, channels last). A *causal* layer's output at frame t depends
only on inputs at frames <= t: its convolutions pad on the left only. ``dtype`` is the computation dtype
(parameters stay float32); inputs are cast to it.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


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
    def __call__(self, x):  # [B, T, C] -> [B, T, features]
        pad = (self.kernel_size - 1) * self.dilation
        if self.causal:
            padding = ((pad, 0),)
        else:
            if pad % 2:
                raise ValueError(f"non-causal Conv1D needs an odd kernel for 'same' length, got {self.kernel_size}")
            padding = ((pad // 2, pad // 2),)
        return nn.Conv(
            self.features, (self.kernel_size,), kernel_dilation=(self.dilation,), padding=padding, dtype=self.dtype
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
    def __call__(self, x, train: bool = False):  # [B, T, width] -> [B, T, width]
        x = x.astype(self.dtype)
        h = nn.silu(LayerNorm(dtype=self.dtype)(x))
        h = Conv1D(self.width, self.kernel_size, self.dilation, self.causal, self.dtype)(h)
        h = nn.silu(LayerNorm(dtype=self.dtype)(h))
        h = nn.Dropout(self.dropout, deterministic=not train)(h)
        h = Conv1D(self.width, 1, dtype=self.dtype)(h)
        return x + h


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
    def __call__(self, x):
        x = jnp.repeat(x, 2, axis=-2)
        return CausalConv1D(self.features, self.kernel_size, dtype=self.dtype)(x)
