"""The trajectory refinement module R (paper Sec. 3.4): root trajectory from local joint motion.

A 1D temporal convolution regressor maps the normalised local features of each frame (``motion.LOCAL``: joint
rotations, root-relative positions, joint velocities, foot contacts; 265 of the 268 dims) to the normalised root
trajectory features ``motion.ROOT`` = (dx, y, dz) (ground-plane displacement since the previous frame and
absolute pelvis height, window frame, metres). At inference the predicted root replaces the generated one
(:meth:`TrajectoryRefiner.refine`), which makes the root consistent with what the legs do and so removes foot
sliding.

Architecture: an input convolution, ``num_blocks`` pre-norm residual blocks (Norm -> SiLU -> Conv -> Norm -> SiLU
-> Conv), and a zero-initialised 1x1 output convolution (a fresh model predicts the dataset mean). All
convolutions have stride 1 and ``kernel_size`` taps with edge (replicate) padding, so the output has the input's
length and the window borders see a plausible continuation rather than zeros. The receptive field is
``1 + (kernel_size - 1) * (1 + 2 * num_blocks)`` frames (21 frames = 1.05 s at 20 fps for the defaults).
LayerNorm normalises each frame over channels, so the receptive field is exact; GroupNorm (``norm="group"``)
pools statistics over the whole window.

Loss (paper eq. 5, :func:`trajectory_loss`): ``lambda_r`` x L1 between root positions (metres; x, z integrated
from the denormalised displacements as in ``motion.decode_root``, plus y) and ``lambda_v`` x L1 between root
velocities (m/s: dx * fps, dz * fps and the backward difference of y).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from scemos_jax import motion

LOCAL_DIM = motion.LOCAL.stop - motion.LOCAL.start  # 265
ROOT_DIM = motion.ROOT.stop - motion.ROOT.start  # 3
NORMS = ("layer", "group")


@dataclasses.dataclass(frozen=True)
class RefinerConfig:
    channels: int = 256
    num_blocks: int = 2
    kernel_size: int = 5
    norm: str = "layer"
    groups: int = 8  # GroupNorm groups (norm="group")
    dropout: float = 0.0
    input_noise: float = 0.0  # std of Gaussian noise added to the normalised inputs while training
    lambda_r: float = 1.0
    lambda_v: float = 1.0
    fps: float = motion.FPS

    def __post_init__(self):
        if self.norm not in NORMS:
            raise ValueError(f"RefinerConfig.norm must be one of {NORMS}, got {self.norm!r}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"RefinerConfig.kernel_size must be odd and >= 1, got {self.kernel_size}")
        if self.channels < 1 or self.num_blocks < 0:
            raise ValueError(f"RefinerConfig: channels >= 1 and num_blocks >= 0 needed, got {self}")
        if self.norm == "group" and self.channels % self.groups:
            raise ValueError(f"RefinerConfig: channels {self.channels} not divisible by groups {self.groups}")
        if not 0 <= self.dropout < 1 or self.input_noise < 0 or self.lambda_r < 0 or self.lambda_v < 0:
            raise ValueError(f"RefinerConfig: invalid settings {self}")

    @property
    def receptive_field(self) -> int:
        """Frames of input that one output frame sees (centred)."""
        return 1 + (self.kernel_size - 1) * (1 + 2 * self.num_blocks)


class _Conv(nn.Module):
    """Stride-1 'same' convolution over time with edge padding; x [B, T, C]."""

    features: int
    kernel_size: int
    zero_init: bool = False

    @nn.compact
    def __call__(self, x):
        p = self.kernel_size // 2
        if p:
            x = jnp.pad(x, ((0, 0), (p, p), (0, 0)), mode="edge")
        kw = {"kernel_init": nn.initializers.zeros} if self.zero_init else {}
        return nn.Conv(self.features, (self.kernel_size,), padding="VALID", **kw)(x)


class TrajectoryRefiner(nn.Module):
    """R(x_local) -> normalised root features; see the module docstring."""

    cfg: RefinerConfig

    def _norm(self, name: str):
        if self.cfg.norm == "group":
            return nn.GroupNorm(num_groups=self.cfg.groups, name=name)
        return nn.LayerNorm(name=name)

    @nn.compact
    def __call__(self, local, train: bool = False):
        """local: [B, T, 265] normalised ``motion.LOCAL`` features -> [B, T, 3] normalised (dx, y, dz).

        Training (``train=True``) uses the "dropout" rng stream for dropout and input noise."""
        c = self.cfg
        if local.shape[-1] != LOCAL_DIM:
            raise ValueError(f"TrajectoryRefiner: expected {LOCAL_DIM} local features, got {local.shape[-1]}")
        x = local.astype(jnp.float32)
        if train and c.input_noise > 0:
            x = x + c.input_noise * jax.random.normal(self.make_rng("dropout"), x.shape)
        h = _Conv(c.channels, c.kernel_size, name="conv_in")(x)  # [B, T, C]
        for i in range(c.num_blocks):
            r = nn.silu(self._norm(f"block{i}_norm1")(h))
            r = _Conv(c.channels, c.kernel_size, name=f"block{i}_conv1")(r)
            r = nn.silu(self._norm(f"block{i}_norm2")(r))
            r = nn.Dropout(c.dropout)(r, deterministic=not train)
            h = h + _Conv(c.channels, c.kernel_size, name=f"block{i}_conv2")(r)
        h = nn.silu(self._norm("norm_out")(h))
        return _Conv(ROOT_DIM, 1, zero_init=True, name="conv_out")(h)

    def refine(self, features, horizontal_only: bool = False):
        """Normalised features [B, T, 268] -> the same with the ROOT slice replaced by the prediction; with
        ``horizontal_only`` only its ground-plane motion (dx, dz), the pelvis height y staying the input's (the
        scene-aware decoder's, which follows the heightmaps)."""
        root = self(features[..., motion.LOCAL])
        if horizontal_only:
            root = jnp.concatenate([root[..., :1], features[..., 1:2], root[..., 2:3]], axis=-1)
        return jnp.concatenate([root, features[..., motion.ROOT.stop :]], axis=-1)


def root_positions(root):
    """Root positions [..., T, 3] (window frame, metres) from raw (denormalised) root features [..., T, 3]
    (dx, y, dz): x/z integrate dx/dz from the origin, skipping frame 0's displacement (it refers to the frame
    before the window, as in ``motion.decode_root``); y is the absolute height."""
    dxz = jnp.cumsum(root[..., 1:, :], axis=-2)
    dxz = jnp.concatenate([jnp.zeros_like(dxz[..., :1, :]), dxz], axis=-2)
    return jnp.stack([dxz[..., 0], root[..., 1], dxz[..., 2]], axis=-1)


def root_velocities(root, fps: float = motion.FPS):
    """Root velocities [..., T, 3] (m/s) from raw root features: (dx, dy, dz) * fps, dy the backward difference
    of the height (0 at frame 0)."""
    y = root[..., 1]
    dy = jnp.concatenate([jnp.zeros_like(y[..., :1]), y[..., 1:] - y[..., :-1]], axis=-1)
    return jnp.stack([root[..., 0], dy, root[..., 2]], axis=-1) * fps


def trajectory_loss(cfg: RefinerConfig, pred, target, mean, std, weights=None):
    """Paper eq. 5 on normalised root features pred/target [B, T, 3], with the dataset's feature statistics
    mean/std [268] (or [3] for the ROOT slice only); weights [B] (padding rows 0).

    Returns (loss, metrics): ``pos_l1`` (m) and ``vel_l1`` (m/s) are means over frames and the 3 axes.
    """
    if mean.shape[-1] != ROOT_DIM:
        mean, std = mean[motion.ROOT], std[motion.ROOT]
    p_raw = pred * std[None, None] + mean[None, None]
    t_raw = target * std[None, None] + mean[None, None]
    b = pred.shape[0]
    w = jnp.ones((b,), jnp.float32) if weights is None else jnp.asarray(weights, jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1.0) * pred.shape[1] * ROOT_DIM
    pos = jnp.abs(root_positions(p_raw) - root_positions(t_raw))
    vel = jnp.abs(root_velocities(p_raw, cfg.fps) - root_velocities(t_raw, cfg.fps))
    pos_l1 = jnp.sum(pos * w[:, None, None]) / denom
    vel_l1 = jnp.sum(vel * w[:, None, None]) / denom
    loss = cfg.lambda_r * pos_l1 + cfg.lambda_v * vel_l1
    return loss, {"loss": loss, "pos_l1": pos_l1, "vel_l1": vel_l1}
