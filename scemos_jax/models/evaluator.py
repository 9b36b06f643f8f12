"""The text-motion evaluator (after Guo et al. 2022, HumanML3D): a motion encoder and a text encoder that map
a motion and its description close together in a shared embedding space.

It measures generated motion the way HumanML3D's protocol does (FID, diversity, R-precision, MM-Dist on its
embeddings; scemos_jax/evaluation/generation_eval.py). It is trained on this project's own data, contrastively
(:func:`contrastive_loss`), and stays frozen afterwards.

- Motion encoder: normalised 268-d features ``[B, L, 268]`` with a frame mask ``[B, L]`` (segments of any length
  up to L, scemos_jax/data/segments.py) -> input projection -> ``downsample`` stride-2 convolutions (L / 4)
  -> ``num_blocks`` pre-norm residual temporal convolution blocks (padding frames zeroed before every
  convolution, so they never leak into real frames)
  -> masked mean and max over time -> MLP -> ``embed_dim``.
- Text encoder: the frozen text encoder's token states ``[B, S, Ct]`` with their mask (the text cache,
  scemos_jax/features/cache.py) -> per-token MLP -> masked mean and max -> MLP -> ``embed_dim``.

Both embeddings are L2-normalised: distances are Euclidean on the unit sphere (in [0, 2]), and cosine
similarity orders them identically. HumanML3D's evaluator embeds without normalising (its MM-Dist of ~3 is on
another scale), so only relative numbers carry over.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from scemos_jax import motion


@dataclasses.dataclass(frozen=True)
class EvaluatorConfig:
    width: int = 128
    downsample: int = 2  # stride-2 convolutions before the blocks (x4 fewer frames)
    num_blocks: int = 2
    kernel_size: int = 5
    text_width: int = 128
    embed_dim: int = 128
    dropout: float = 0.1
    init_temperature: float = 0.07  # softmax temperature of the contrastive loss (learned, as log 1/t)
    max_frames: int = 240
    feature_dim: int = motion.FEATURE_DIM

    def __post_init__(self):
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"EvaluatorConfig.kernel_size must be odd, got {self.kernel_size}")
        if (
            min(self.width, self.text_width, self.embed_dim, self.max_frames) < 1
            or min(self.num_blocks, self.downsample) < 0
        ):
            raise ValueError(f"EvaluatorConfig: sizes must be positive, got {self}")
        if self.max_frames % (2**self.downsample):
            raise ValueError(f"EvaluatorConfig: max_frames must be a multiple of 2^downsample, got {self}")
        if not 0 <= self.dropout < 1 or self.init_temperature <= 0:
            raise ValueError(f"EvaluatorConfig: dropout in [0, 1) and init_temperature > 0 needed, got {self}")


def _masked_pool(x, mask):
    """Mean and max over axis 1 of x [B, L, C] where mask [B, L] is True -> [B, 2C]."""
    m = mask[..., None].astype(x.dtype)
    count = jnp.maximum(m.sum(axis=1), 1.0)
    mean = (x * m).sum(axis=1) / count
    big = jnp.asarray(-1e9, x.dtype)
    mx = jnp.where(mask[..., None], x, big).max(axis=1)
    mx = jnp.where(mask.any(axis=1, keepdims=True), mx, 0.0)
    return jnp.concatenate([mean, mx], axis=-1)


class MotionEncoder(nn.Module):
    cfg: EvaluatorConfig

    @nn.compact
    def __call__(self, features, frames, train: bool = False):
        """features [B, L, 268] (normalised, padding 0), frames [B, L] bool -> embeddings [B, E] (unit norm)."""
        c = self.cfg
        keep = frames[..., None].astype(jnp.float32)
        h = nn.Dense(c.width, name="proj")(features) * keep  # [B, L, W]
        for i in range(c.downsample):  # strided convolutions: L -> L / 2^downsample (HumanML3D's is 4x too)
            h = nn.Conv(c.width, (4,), strides=(2,), padding=((1, 1),), name=f"down{i}")(nn.silu(h))
            frames = frames[:, ::2] | frames[:, 1::2]  # a coarse step is real when either frame is
            keep = frames[..., None].astype(jnp.float32)
            h = h * keep
        for i in range(c.num_blocks):
            y = nn.LayerNorm(name=f"block{i}_norm")(h)
            y = nn.silu(y) * keep
            y = nn.Conv(c.width, (c.kernel_size,), padding="SAME", name=f"block{i}_conv")(y)
            y = nn.Dropout(c.dropout, deterministic=not train)(y)
            h = (h + y) * keep
        pooled = _masked_pool(nn.LayerNorm(name="out_norm")(h), frames)  # [B, 2W]
        z = nn.Dense(c.width, name="head0")(pooled)
        z = nn.Dense(c.embed_dim, name="head1")(nn.silu(z))
        return _unit(z)


class TextEncoder(nn.Module):
    cfg: EvaluatorConfig

    @nn.compact
    def __call__(self, tokens, mask, train: bool = False):
        """tokens [B, S, Ct] frozen token states, mask [B, S] bool -> embeddings [B, E] (unit norm)."""
        c = self.cfg
        h = nn.Dense(c.text_width, name="tok0")(tokens)
        h = nn.Dense(c.text_width, name="tok1")(nn.silu(h))
        pooled = _masked_pool(h, mask)
        pooled = nn.Dropout(c.dropout, deterministic=not train)(pooled)
        z = nn.Dense(c.text_width, name="head0")(pooled)
        z = nn.Dense(c.embed_dim, name="head1")(nn.silu(z))
        return _unit(z)


def _unit(z):
    return z / jnp.sqrt(jnp.sum(z * z, axis=-1, keepdims=True) + 1e-12)


class TextMotionEvaluator(nn.Module):
    """Both encoders and the learned contrastive temperature; ``__call__`` embeds a batch of pairs."""

    cfg: EvaluatorConfig

    def setup(self):
        self.motion = MotionEncoder(self.cfg)
        self.text = TextEncoder(self.cfg)
        self.log_scale = self.param("log_scale", lambda k: jnp.log(jnp.asarray(1.0 / self.cfg.init_temperature)))

    def __call__(self, features, frames, tokens, mask, train: bool = False):
        """-> (motion embeddings [B, E], text embeddings [B, E], logit scale [])."""
        return self.motion(features, frames, train), self.text(tokens, mask, train), self.scale()

    def scale(self):
        return jnp.exp(jnp.clip(self.log_scale, 0.0, jnp.log(100.0)))

    def embed_motion(self, features, frames):
        return self.motion(features, frames, False)

    def embed_text(self, tokens, mask):
        return self.text(tokens, mask, False)


def contrastive_loss(motion_emb, text_emb, scale, text_ids, valid=None):
    """Symmetric InfoNCE over a batch of (motion, text) pairs ``[B, E]`` with logit ``scale``.

    Pairs that share a text (the synthetic world's templated texts repeat) are not negatives of each other:
    their off-diagonal logits are masked out. ``valid`` [B] drops padding rows. Returns (loss, metrics) with the
    in-batch retrieval accuracy of both directions."""
    b = motion_emb.shape[0]
    valid = jnp.ones((b,), bool) if valid is None else valid
    logits = scale * motion_emb @ text_emb.T  # [B, B]
    same = text_ids[:, None] == text_ids[None, :]
    eye = jnp.eye(b, dtype=bool)
    keep = (~same | eye) & valid[None, :] & valid[:, None]
    logits = jnp.where(keep, logits, -1e9)
    lm = jax.nn.log_softmax(logits, axis=1)  # motion -> text
    lt = jax.nn.log_softmax(logits, axis=0)  # text -> motion
    diag_m, diag_t = jnp.diagonal(lm), jnp.diagonal(lt)
    w = valid.astype(jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    loss = -0.5 * ((diag_m + diag_t) * w).sum() / n
    acc_m = ((jnp.argmax(logits, axis=1) == jnp.arange(b)).astype(jnp.float32) * w).sum() / n
    acc_t = ((jnp.argmax(logits, axis=0) == jnp.arange(b)).astype(jnp.float32) * w).sum() / n
    pos = (jnp.sum(motion_emb * text_emb, axis=-1) * w).sum() / n
    return loss, {"loss": loss, "acc_motion_to_text": acc_m, "acc_text_to_motion": acc_t, "pos_cosine": pos,
                  "scale": scale}  # fmt: skip
