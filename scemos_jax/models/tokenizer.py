"""Geometry-grounded motion tokenizer (paper Sec. 3.3): a VQ-VAE whose decoder also sees local scene cues.

    E(X) -> Z [B, n, Dz] -> Q (EMA codebook) -> Z_q -> D(Z_q, H) -> X^ [B, N, 268]

* Encoder E: 1D convolutions, stride-2 downsampling (N = 80 frames -> n = 20 tokens with ``down=2``), pre-norm
  ResNet blocks (LayerNorm over channels, SiLU). Not causal; it only runs on ground-truth motion.
* Quantiser: :class:`~scemos_jax.models.quantizer.VectorQuantizer` (EMA, dead-code reset, first-batch init).
* Interaction decoder D: a scene encoder turns each token's cue into features, fused with that token's code
  (``fusion``: ``"concat"`` per token, the paper's choice; ``"film"``, A4a; ``"xattn"``, A4b: the token
  attends over the cue's 4 x 4 spatial features), then causal 1D convolutions, causal ResNet blocks and causal
  upsampling (repeat x2 + causal conv) back to N frames. Frames ``4i .. 4i+3`` of token i depend only on codes
  and cues of tokens <= i (tested bit-for-bit), which the token-by-token generation loop relies on.

Scene cues per token (``scene``):

* ``"heightmap"``: a ``g x g`` local heightmap (:func:`scemos_jax.scene.heightmap.sample_heightmaps`), world
  heights in metres with nothing subtracted: the decoder learns heights relative to the floor (y = 0), which is
  what "sit on a surface at height h" needs; the code carries the body's own height.
* ``"voxel"`` (A3): a ``g x g x L`` local occupancy grid (:func:`scemos_jax.scene.occupancy.sample_occupancy`),
  layers at absolute heights ``(l + 0.5) * voxel_height / L``; the L layers are the channels of the scene CNN.
* ``"none"`` (A1): no scene path at all (no parameters; any cue passed in is ignored).

Token i's cue is taken at the last frame of token i-1 (frame ``4i - 1``), token 0's at frame 0 (DESIGN.md), from
the root position and heading at those frames (:func:`token_cue_points`).

A2 (heightmap resolution, "by varying the radius of interaction"): the A2 configs keep the cell size of the
default grid (1.2 m / 32 = 3.75 cm) and change the radius: 16 x 16 covers +-0.3 m, 64 x 64 covers +-1.2 m.

Loss (paper eq. 4): ``L = lambda_rec * L_rec + commitment`` with ``commitment = beta * mean ||sg[Z_q] - Z||^2``
(from the quantiser). ``L_rec`` is the weighted mean of per-group smooth-L1 (beta 1, on Z-normalised features)
over the groups root / rotations / positions / velocities / contacts, ``sum_g w_g L_g / sum_g w_g``, plus
``w_joints_m`` times an L1 on the decoded joint positions in metres (window frame, from denormalised features;
off by default). Contacts are regressed like the other channels on their normalised values (a smooth-L1, not
a BCE): every group then has the same scale and the decoder's output stays one linear layer; decoded contacts
are thresholded at 0.5 after denormalisation.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from scemos_jax import motion
from scemos_jax.models.layers import (
    CausalConv1D,
    CausalUpsample1D,
    Conv1D,
    Downsample1D,
    LayerNorm,
    ResBlock1D,
    conv_state_shape,
)
from scemos_jax.models.quantizer import VectorQuantizer
from scemos_jax.rotations import xp_of
from scemos_jax.scene.heightmap import sample_heightmaps
from scemos_jax.scene.occupancy import sample_occupancy

SCENES = ("heightmap", "none", "voxel")
FUSIONS = ("concat", "film", "xattn")
SCENE_STEMS = ("patch", "conv")
LOSS_GROUPS = {
    "root": motion.ROOT,
    "rot": motion.ROT,
    "pos": motion.POS,
    "vel": motion.VEL,
    "contact": motion.CONTACT,
}


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
    """Hyper-parameters of the motion tokenizer (paper defaults: Sec. 4.1). Lengths in frames (20 fps),
    extents and heights in metres."""

    feature_dim: int = motion.FEATURE_DIM
    window: int = 80  # N frames per window
    down: int = 2  # stride-2 stages: N / 2**down tokens (80 -> 20)
    width: int = 512
    depth: int = 2  # ResNet blocks per stage
    dilation_growth: int = 3  # dilations 1, 3, 9, ... within a stage
    codebook_size: int = 1024
    code_dim: int = 512
    beta: float = 0.1
    ema_decay: float = 0.99
    # EMA assignments per training call below which a code is reset. T2M-GPT resets below 1.0 with 8 vectors
    # per code per batch (4096 / 512); at the paper's batch (128 x 20 / 1024 = 2.5) the same ratio gives ~0.3.
    reset_threshold: float = 0.25
    scene: str = "heightmap"  # "heightmap" | "none" (A1) | "voxel" (A3)
    heightmap_grid: int = 32  # g (A2a: 16, A2b: 64); 4 * 2**k
    heightmap_extent: float = 0.6  # half side of the local square, metres (A2a: 0.3, A2b: 1.2)
    voxel_grid: int = 32  # A3: cells per side on the same square as the heightmap
    voxel_layers: int = 16  # A3: height layers
    voxel_height: float = 2.0  # A3: world height covered by the layers, metres
    fusion: str = "concat"  # "concat" (paper) | "film" (A4a) | "xattn" (A4b)
    scene_channels: int = 32  # base channels of the scene encoder (its 4 x 4 map has 4 x as many)
    # the scene encoder's first stage (SceneEncoder): "patch" (4 x 4 patches, dense embedding) or "conv" (the
    # first design, 3x3 convolutions from the full resolution down; runs saved before this field read "conv")
    scene_stem: str = "patch"
    scene_dim: int = 128  # per-token scene feature size
    attn_heads: int = 4  # A4b
    dropout: float = 0.0
    dtype: str = "float32"  # computation dtype of the convolutions ("bfloat16" on GPUs); VQ stays float32
    lambda_rec: float = 1.0
    w_root: float = 1.0
    w_rot: float = 1.0
    w_pos: float = 1.0
    w_vel: float = 1.0
    w_contact: float = 1.0
    w_joints_m: float = 0.0  # L1 on decoded joint positions (metres); 0 disables it

    def __post_init__(self):
        self.validate()

    @property
    def frames_per_token(self) -> int:
        return 2**self.down

    @property
    def num_tokens(self) -> int:
        return self.window // self.frames_per_token

    @property
    def cue_shape(self) -> tuple[int, ...]:
        """Per-token cue shape: (g, g) heightmap, (g, g, L) occupancy, () none."""
        if self.scene == "heightmap":
            return (self.heightmap_grid, self.heightmap_grid)
        if self.scene == "voxel":
            return (self.voxel_grid, self.voxel_grid, self.voxel_layers)
        return ()

    @property
    def compute_dtype(self):
        return jnp.dtype(self.dtype)

    def validate(self) -> None:
        def bad(msg):
            raise ValueError(f"TokenizerConfig: {msg}")

        if self.scene not in SCENES:
            bad(f"scene must be one of {SCENES}, got {self.scene!r}")
        if self.fusion not in FUSIONS:
            bad(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.scene_stem not in SCENE_STEMS:
            bad(f"scene_stem must be one of {SCENE_STEMS}, got {self.scene_stem!r}")
        if self.down < 0 or self.window < 1 or self.window % (2**self.down):
            bad(f"window {self.window} must be a positive multiple of 2**down = {2**self.down}")
        for name in ("feature_dim", "width", "codebook_size", "code_dim", "scene_channels", "scene_dim"):
            if getattr(self, name) < 1:
                bad(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.depth < 0 or self.dilation_growth < 1:
            bad(f"depth must be >= 0 and dilation_growth >= 1, got {self.depth}, {self.dilation_growth}")
        for name in ("heightmap_grid", "voxel_grid"):
            g = getattr(self, name)
            if g < 4 or g % 4 or (g // 4) & (g // 4 - 1):
                bad(f"{name} must be 4 * 2**k (4, 8, 16, 32, 64, ...), got {g}")
        if not self.heightmap_extent > 0 or not self.voxel_height > 0 or self.voxel_layers < 1:
            bad("heightmap_extent and voxel_height must be > 0 and voxel_layers >= 1")
        if not 0.0 < self.ema_decay < 1.0 or self.reset_threshold < 0 or self.beta < 0:
            bad(
                f"ema_decay must be in (0, 1), reset_threshold and beta >= 0; got {self.ema_decay}, "
                f"{self.reset_threshold}, {self.beta}"
            )
        if self.fusion == "xattn" and self.width % self.attn_heads:
            bad(f"width {self.width} must be a multiple of attn_heads {self.attn_heads}")
        if self.dtype not in ("float32", "bfloat16", "float16"):
            bad(f"dtype must be float32, bfloat16 or float16, got {self.dtype!r}")
        weights = (self.w_root, self.w_rot, self.w_pos, self.w_vel, self.w_contact)
        if min(weights) < 0 or sum(weights) <= 0 or self.w_joints_m < 0:
            bad(f"loss weights must be >= 0 with a positive sum, got {weights}, w_joints_m={self.w_joints_m}")

    @classmethod
    def ablation(cls, name: str, **overrides) -> TokenizerConfig:
        """The tokenizer of a paper row: "full" (SceMoS), "A1", "A2a", "A2b", "A3", "A4a", "A4b"; ``overrides``
        replace fields afterwards (e.g. a tiny width for tests)."""
        if name not in ABLATIONS:
            raise ValueError(f"unknown tokenizer ablation {name!r}; known: {sorted(ABLATIONS)}")
        return cls(**{**ABLATIONS[name], **overrides})


ABLATIONS: dict[str, dict[str, Any]] = {
    "full": {},
    "A1": {"scene": "none"},
    "A2a": {"heightmap_grid": 16, "heightmap_extent": 0.3},  # same 3.75 cm cells, smaller radius
    "A2b": {"heightmap_grid": 64, "heightmap_extent": 1.2},
    "A3": {"scene": "voxel"},
    "A4a": {"fusion": "film"},
    "A4b": {"fusion": "xattn"},
}


class MotionEncoder(nn.Module):
    """E: features [B, N, D] -> latents [B, N / 2**down, code_dim] (float32)."""

    cfg: TokenizerConfig

    @nn.compact
    def __call__(self, x, train: bool = False):
        c, dt = self.cfg, self.cfg.compute_dtype
        h = nn.silu(Conv1D(c.width, 3, dtype=dt)(x))
        for _ in range(c.down):
            h = Downsample1D(c.width, dtype=dt)(h)
            for d in range(c.depth):
                h = ResBlock1D(c.width, c.dilation_growth**d, dropout=c.dropout, dtype=dt)(h, train)
        h = nn.silu(LayerNorm(dtype=dt)(h))
        return Conv1D(c.code_dim, 3, dtype=dt)(h).astype(jnp.float32)


class SceneEncoder(nn.Module):
    """Per-cue encoder: cues [M, g, g, C] -> (vector [M, out_dim], spatial features [M, 16, C'] of a 4 x 4 map).

    ``stem="patch"`` (default): the cue is cut into a 4 x 4 grid of (g/4) x (g/4) patches; each patch is
    embedded by a dense layer ((g/4)^2 C heights into 4 x channels features: lossless when that is at least as
    many, as at the paper's 32 channels, 128 features for an 8 x 8 patch) and a residual per-patch layer
    (LayerNorm, SiLU); no work at the full g x g resolution. ``stem="conv"``: the first design -- a 3x3 stem
    convolution at full resolution, then stride-2 3x3 convolutions (LayerNorm, SiLU) until the map is 4 x 4
    (32 x 32 cues: 31 GMAC per 2,560 cues at 32 channels against ~1.7 for the patch stem). Either way the
    vector is a dense layer over the flattened 4 x 4 map (keeps where things are: ahead / behind / left /
    right)."""

    channels: int
    out_dim: int
    dtype: Any = jnp.float32
    stem: str = "patch"

    @nn.compact
    def __call__(self, x):
        m, g = x.shape[0], x.shape[1]
        x = x.astype(self.dtype)
        if self.stem == "patch":
            p, ch = g // 4, self.channels * 4
            x = x.reshape(m, 4, p, 4, p, -1).transpose(0, 1, 3, 2, 4, 5).reshape(m, 16, -1)  # [M, 16, p*p*C]
            x = nn.silu(LayerNorm(dtype=self.dtype)(nn.Dense(ch, dtype=self.dtype)(x)))
            x = x + nn.Dense(ch, dtype=self.dtype)(x)
            spatial = nn.silu(LayerNorm(dtype=self.dtype)(x))
        else:
            x = nn.silu(nn.Conv(self.channels, (3, 3), padding="SAME", dtype=self.dtype)(x))
            ch = self.channels
            for i in range(round(math.log2(g // 4))):
                ch = self.channels * 2 ** min(i + 1, 2)
                x = nn.Conv(ch, (3, 3), strides=(2, 2), padding="SAME", dtype=self.dtype)(x)
                x = nn.silu(LayerNorm(dtype=self.dtype)(x))
            spatial = x.reshape(m, 16, ch)
        vec = nn.silu(nn.Dense(self.out_dim, dtype=self.dtype)(spatial.reshape(m, 16 * ch)))
        return vec, spatial


class InteractionDecoder(nn.Module):
    """D(Z_q, H): codes [B, n, code_dim] and cues [B, n, *cue_shape] -> normalised features [B, n * 2**down, D].

    Causal per token (module docstring). With ``states`` (:func:`decoder_stream_state`, then what the previous
    call returned) the n tokens are decoded as the next chunk of a stream: ``(features, new states)``, the
    frames the whole-sequence call gives for these tokens (each token decoded once; scemos_jax/generation.py)."""

    cfg: TokenizerConfig

    @nn.compact
    def __call__(self, z_q, cue=None, train: bool = False, states=None):
        c, dt = self.cfg, self.cfg.compute_dtype
        b, n = z_q.shape[:2]
        new_states = []

        def run(layer, h, *args):  # a causal layer, streamed when states are given
            if states is None:
                return layer(h, *args)
            y, st = layer(h, *args, state=states[len(new_states)])
            new_states.append(st)
            return y

        x = z_q.astype(dt)  # [B, n, Dz]
        if c.scene != "none":
            if cue is None or tuple(cue.shape) != (b, n, *c.cue_shape):
                raise ValueError(
                    f"InteractionDecoder (scene={c.scene!r}): expected cues of shape {(b, n, *c.cue_shape)}, "
                    f"got {None if cue is None else tuple(cue.shape)}"
                )
            cues = cue.reshape(b * n, *c.cue_shape)
            if c.scene == "heightmap":
                cues = cues[..., None]  # one channel: world height (metres)
            vec, spatial = SceneEncoder(c.scene_channels, c.scene_dim, dt, c.scene_stem, name="scene_encoder")(cues)
            vec = vec.reshape(b, n, c.scene_dim)
            if c.fusion == "concat":
                x = jnp.concatenate([x, vec], axis=-1)
        h = run(CausalConv1D(c.width, 3, dtype=dt), x)  # [B, n, W]
        if c.scene != "none" and c.fusion == "film":
            # zero init: the modulation starts as the identity, so early training sees a plain decoder
            gb = nn.Dense(2 * c.width, kernel_init=nn.initializers.zeros, dtype=dt, name="film")(vec)
            h = h * (1.0 + gb[..., : c.width]) + gb[..., c.width :]
        elif c.scene != "none" and c.fusion == "xattn":
            pos = self.param("xattn_pos", nn.initializers.normal(0.02), (1, *spatial.shape[1:]), jnp.float32)
            kv = spatial + pos.astype(dt)
            q = LayerNorm(dtype=dt)(h).reshape(b * n, 1, c.width)  # each token attends to its own cue only
            a = nn.MultiHeadDotProductAttention(c.attn_heads, qkv_features=c.width, out_features=c.width, dtype=dt)(
                q, kv
            )
            h = h + a.reshape(b, n, c.width)
        h = nn.silu(h)
        for _ in range(c.down):
            for d in range(c.depth):
                dil = c.dilation_growth ** (c.depth - 1 - d)
                h = run(ResBlock1D(c.width, dil, causal=True, dropout=c.dropout, dtype=dt), h, train)
            h = run(CausalUpsample1D(c.width, dtype=dt), h)
        h = nn.silu(LayerNorm(dtype=dt)(run(CausalConv1D(c.width, 3, dtype=dt), h)))
        out = run(CausalConv1D(c.feature_dim, 3, dtype=dt), h).astype(jnp.float32)
        return out if states is None else (out, tuple(new_states))


def decoder_stream_state(cfg: TokenizerConfig, batch: int) -> tuple[jax.Array, ...]:
    """The decoder's streaming state before the first token: zeros, one array per causal convolution in the
    order :class:`InteractionDecoder` calls them (its input convolution, per stage the ResNet blocks' dilated
    convolutions and the upsampling, the two output convolutions)."""
    concat_scene = cfg.scene != "none" and cfg.fusion == "concat"
    shapes = [conv_state_shape(batch, cfg.code_dim + (cfg.scene_dim if concat_scene else 0))]
    for _ in range(cfg.down):
        shapes += [conv_state_shape(batch, cfg.width, 3, cfg.dilation_growth ** (cfg.depth - 1 - d))
                   for d in range(cfg.depth)]  # fmt: skip
        shapes.append(conv_state_shape(batch, cfg.width))
    shapes += [conv_state_shape(batch, cfg.width)] * 2
    return tuple(jnp.zeros(s, cfg.compute_dtype) for s in shapes)


class MotionTokenizer(nn.Module):
    """The VQ-VAE. Inputs are Z-normalised features [B, N, D]; outputs likewise.

    ``__call__(features, cue, train, mask) -> (recon [B, N, D], aux)`` with aux from the quantiser plus ``z``
    (pre-quantisation latents). Apply with ``mutable=["vq"]`` and ``rngs={"vq_reset": key}`` when
    ``train=True`` (and ``"dropout"`` if ``cfg.dropout > 0``). Methods (``apply(..., method=...)``): ``encode``,
    ``quantize``, ``decode``, ``lookup``, ``tokenize``, ``decode_indices``.
    """

    cfg: TokenizerConfig

    def setup(self):
        c = self.cfg
        self.encoder = MotionEncoder(c)
        self.quantizer = VectorQuantizer(c.codebook_size, c.code_dim, c.beta, c.ema_decay, c.reset_threshold)
        self.decoder = InteractionDecoder(c)

    def encode(self, features, train: bool = False):
        """Latents Z [B, n, code_dim] of normalised features [B, N, D]."""
        c = self.cfg
        if features.ndim != 3 or features.shape[-1] != c.feature_dim or features.shape[1] % c.frames_per_token:
            raise ValueError(
                f"MotionTokenizer: features must be [B, N, {c.feature_dim}] with N a multiple of "
                f"{c.frames_per_token}, got {tuple(features.shape)}"
            )
        return self.encoder(features, train)

    def quantize(self, z, train: bool = False, mask=None):
        """(Z_q straight-through [B, n, code_dim], quantiser aux). ``mask`` [B] marks valid windows."""
        tok_mask = None if mask is None else jnp.broadcast_to(jnp.asarray(mask)[:, None], z.shape[:2])
        return self.quantizer(z, train, tok_mask)

    def decode(self, z_q, cue=None, train: bool = False):
        """Normalised features [B, n * 2**down, D] from codes [B, n, code_dim] and cues [B, n, *cue_shape]."""
        return self.decoder(z_q, cue, train)

    def lookup(self, indices):
        """Code vectors [B, n, code_dim] of token indices [B, n]."""
        return self.quantizer.lookup(indices)

    def tokenize(self, features):
        """Token indices [B, n] (int32) of normalised features [B, N, D]; no state change."""
        return self.quantizer.encode(self.encode(features))

    def decode_indices(self, indices, cue=None):
        """Normalised features [B, n * 2**down, D] from token indices [B, n] and cues."""
        return self.decode(self.lookup(indices), cue)

    def decode_stream(self, indices, cue, states):
        """The next tokens of a stream: (features [B, m * 2**down, D], new states) from token indices [B, m],
        their cues and the states :func:`decoder_stream_state` starts with (inference: no dropout)."""
        return self.decoder(self.lookup(indices), cue, False, states)

    def __call__(self, features, cue=None, train: bool = False, mask=None):
        z = self.encode(features, train)
        z_q, aux = self.quantize(z, train, mask)
        recon = self.decode(z_q, cue, train)
        return recon, {**aux, "z": z}


def token_cue_frames(num_frames: int, down: int = 4) -> np.ndarray:
    """Frame of each token's cue [n]: token 0 -> frame 0, token i -> frame ``down * i - 1`` (last frame of the
    previous token). ``down`` is frames per token (4 for the paper)."""
    if down < 1 or num_frames % down:
        raise ValueError(f"num_frames {num_frames} must be a positive multiple of frames per token {down}")
    return np.maximum(np.arange(num_frames // down) * down - 1, 0)


def token_cue_points(features_raw, start, down: int = 4):
    """World root (x, z) and heading at each token's cue frame.

    Args:
      features_raw: [B, N, 268] denormalised features of windows (window frame).
      start: [B, 3] start poses (x0, z0, heading0) of the windows (window frame -> world).
      down: frames per token.
    Returns:
      xz [B, n, 2] world metres and heading [B, n] world radians in [-pi, pi] (window heading + heading0),
      taken at :func:`token_cue_frames`. NumPy or JAX, following the inputs; jittable.
    """
    xp = xp_of(features_raw, start)
    frames = token_cue_frames(features_raw.shape[-2], down)
    root, heading = motion.decode_root(features_raw)  # [B, N, 3], [B, N] window frame
    root, heading = root[..., frames, :], heading[..., frames]
    world = motion.window_to_world(root, start[..., None, :])  # [B, n, 3]
    h = heading + start[..., None, 2]
    return xp.stack([world[..., 0], world[..., 2]], axis=-1), xp.arctan2(xp.sin(h), xp.cos(h))


def check_context(cfg: TokenizerConfig, context) -> None:
    """Raises ValueError when ``context`` lacks what ``cfg.scene`` needs (rasters / occupancy, norm stats)."""
    if not isinstance(context, dict):
        raise ValueError(f"tokenizer context must be a dict, got {type(context).__name__}")
    for k in ("norm_mean", "norm_std"):
        if context.get(k) is None or tuple(np.shape(context[k])) != (cfg.feature_dim,):
            raise ValueError(f"tokenizer context needs {k!r} of shape ({cfg.feature_dim},)")
    need = {"heightmap": "rasters", "voxel": "occupancy"}.get(cfg.scene)
    if need is not None and context.get(need) is None:
        raise ValueError(f"tokenizer with scene={cfg.scene!r} needs context[{need!r}] (got None)")


def sample_scene_cue(cfg: TokenizerConfig, context, scene, xz, heading):
    """Per-token cues [B, n, *cfg.cue_shape] for scene indices [B], root xz [B, n, 2] and heading [B, n]
    (world), from the context's RasterStack / OccupancyStack; None for ``scene="none"``. Jittable."""
    scene = jnp.asarray(scene, jnp.int32)[:, None]  # [B, 1]: one scene per window
    if cfg.scene == "heightmap":
        return sample_heightmaps(
            context["rasters"], scene, xz, heading, grid=cfg.heightmap_grid, half_extent=cfg.heightmap_extent
        )
    if cfg.scene == "voxel":
        return sample_occupancy(
            context["occupancy"], scene, xz, heading, grid=cfg.voxel_grid, layers=cfg.voxel_layers,
            half_extent=cfg.heightmap_extent, height=cfg.voxel_height,
        )  # fmt: skip
    return None


def denormalize(x, mean, std):
    """Raw features from normalised ones; mean/std [D] arrays (e.g. from the context)."""
    lead = (1,) * (x.ndim - 1)
    return x * std.reshape(*lead, -1) + mean.reshape(*lead, -1)


def smooth_l1(x):
    """Smooth-L1 (Huber, beta = 1) of residuals: 0.5 x^2 for |x| < 1, else |x| - 0.5."""
    a = jnp.abs(x)
    return jnp.where(a < 1.0, 0.5 * x * x, a - 0.5)


def tokenizer_loss(cfg: TokenizerConfig, recon, target, commitment, mask=None, norm_mean=None, norm_std=None):
    """The tokenizer's loss (module docstring) -> (loss, parts).

    recon, target  [B, N, D] normalised features
    commitment     scalar (already multiplied by beta)
    mask           [B] valid windows (None: all)
    norm_mean/std  [D] statistics; needed only when ``cfg.w_joints_m > 0``
    parts: ``rec``, ``commitment``, ``rec_<group>`` per group and ``joints_l1_m`` (when enabled).
    """
    b = recon.shape[0]
    w = jnp.ones((b,), jnp.float32) if mask is None else jnp.asarray(mask).astype(jnp.float32)
    n_valid = jnp.maximum(jnp.sum(w), 1.0)
    per = smooth_l1(recon - target)  # [B, N, D]
    weights = {"root": cfg.w_root, "rot": cfg.w_rot, "pos": cfg.w_pos, "vel": cfg.w_vel, "contact": cfg.w_contact}
    parts, rec = {}, 0.0
    for name, sl in LOSS_GROUPS.items():
        g = jnp.sum(jnp.mean(per[..., sl], axis=(-2, -1)) * w) / n_valid
        parts[f"rec_{name}"] = g
        rec = rec + weights[name] * g
    rec = rec / sum(weights.values())
    if cfg.w_joints_m > 0:
        if norm_mean is None or norm_std is None:
            raise ValueError("tokenizer_loss: w_joints_m > 0 needs norm_mean and norm_std")
        p = motion.decode_positions(denormalize(recon, norm_mean, norm_std))
        t = motion.decode_positions(denormalize(target, norm_mean, norm_std))
        j = jnp.sum(jnp.mean(jnp.abs(p - t), axis=(-3, -2, -1)) * w) / n_valid
        parts["joints_l1_m"] = j
        rec = rec + cfg.w_joints_m * j
    parts["rec"] = rec
    parts["commitment"] = commitment
    return cfg.lambda_rec * rec + commitment, parts
