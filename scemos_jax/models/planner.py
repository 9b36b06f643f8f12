"""The global motion planner (paper Sec. 3.2): a causal transformer over motion tokens, conditioned on text and
the BEV image features, with classifier-free guidance and a KV-cached decoder.

Vocabulary: the tokenizer's ``K = codebook_size`` codes are ids ``0 .. K-1``; ``START = K`` opens every
sequence, ``END = K + 1`` follows the last motion token, ``PAD = K + 2`` fills the rest. ``V = K + 3``.

Conditioning (``PlannerConfig.conditioning``):

* ``"prefix"`` (default; the paper's inference section "feed F_text and F_dino as a prefix"): the projected text
  features -- the token sequence with its mask (``text_input="tokens"``) or one pooled vector
  (``text_input="pooled"``) -- and the projected image patches are laid out before the start token, each slot
  with its own learned type and position embedding. The prefix attends **bidirectionally** among itself (it is
  known in full before decoding starts, so nothing is gained by a causal prefix, and its cache is computed in
  one pass); padded text slots are masked as keys. Motion tokens attend to the whole prefix and causally to
  tokens at positions <= their own. The prefix never attends to tokens.
* ``"concat"`` (the method section, Fig. 2): no prefix; each input token is its embedding + its positional
  embedding + linear projections of the pooled text vector (masked mean of the token features when given a
  sequence) and of the mean image patch feature.

Classifier-free guidance: during training the text and the image are dropped per example (``cond_drop_prob``
drops both together, ``text_drop_prob`` / ``image_drop_prob`` drop each one independently on top), with masks
drawn from an explicit key. A dropped condition is replaced by learned null embeddings in the projected space:
dropped text becomes a single null slot (the other text slots are masked out, so not even the prompt length
leaks), a dropped image becomes a learned null vector in every patch slot. The unconditional model used for
guidance drops both. At sampling, ``logits = uncond + s * (cond - uncond)``, with cond and uncond stacked in one
batched forward.

Decoding (:func:`generate`) is one jitted function: a prefill pass computes the prefix keys/values, then a
``lax.scan`` over positions runs one token per step against a fixed-size KV cache. Its shapes depend only on
(batch, text length, number of tokens), so it compiles once per shape, never per token or per prompt. The
unconditional rows' prefix depends on the weights and the shapes only; ``generate(uncond_cache=)`` keeps it between
calls (the generation loop does), so that only the conditional rows are prefilled. On CPU, a token step's products
of its 2 guidance rows run row by row (:func:`scemos_jax.models.layers.few_row_dot_general`).

Pre-LN blocks: ``x + Attn(LN(x))``, ``x + MLP(LN(x))``, a final LN and a linear head to ``V`` logits.

Beyond the paper (off by default): an auxiliary goal head says where the text's target lies in the body frame
(``goal_weight``), either from the start token's output (``goal_head="token"``) or by a text-query / patch-key
soft-argmax over the ego view's patches (``"view"``, :class:`GoalGrounding`), which can also be trained on
grounding examples of rooms without motion (scemos_jax/synth/grounding.py). With ``goal_input`` its goal
(gradient stopped) is one more prefix slot of the decoder, so the tokens are planned towards it; it is computed
from the text and the view only, and the null condition of classifier-free guidance drops it with them.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from scemos_jax.models.layers import LayerNorm, few_row_dot_general

CONDITIONINGS = ("prefix", "concat")
TEXT_INPUTS = ("tokens", "pooled")
UNCOND_MODES = ("all", "text", "image")
_NEG = -1e9  # masked attention score; exp() underflows to exactly 0 in float32
GOAL_MODE_ITERS = 10  # mean-shift steps of attention_mode (radius 1 m, the 60-room CPU recipe's views: at most 8)
GOAL_SCALE_M = 4.0  # the goal head predicts the target's body-frame (x, z) in units of this many metres
GOAL_HEADS = ("token", "view")
POSE_CHANNELS = 4  # the last channels of every image patch: the start pose in the view (data/planner_data.py)
# half the width (m) of the ego view on the floor: EGO_HEIGHT * tan(EGO_FOV / 2) of scemos_jax/scene/bev.py
EGO_HALF_WIDTH_M = 6.0 * float(np.tan(np.radians(40.0)))


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Planner hyper-parameters (paper Sec. 4.1 defaults: 8 layers, 8 heads, width 512, 1024 codes, 20 tokens,
    49 DINOv2-B patches of 768, T5-large text of 1024)."""

    num_layers: int = 8
    num_heads: int = 8
    width: int = 512
    mlp_ratio: int = 4
    dropout: float = 0.1
    codebook_size: int = 1024
    max_tokens: int = 20  # motion tokens per sequence; positions = max_tokens + 1 (start .. last code)
    text_dim: int = 1024
    image_dim: int = 768
    image_patches: int = 49
    # the goal head's own patch grid (0: it reads the decoder's image_patches): with goal_patches = n * n, every
    # image input carries n x n finer patches after the decoder's (an encoder's fine_grid, e.g.
    # "dinov2-imgfocus+g16": 16 x 16 patches of 0.63 m on the ego view's floor, against the 7 x 7 grid's 1.4 m)
    goal_patches: int = 0
    max_text_tokens: int = 64  # text slots of the prefix (token input); longer prompts are an error
    conditioning: str = "prefix"
    text_input: str = "tokens"
    cond_drop_prob: float = 0.1  # drop text and image together (trains the unconditional model)
    text_drop_prob: float = 0.0  # in addition, drop the text alone
    image_drop_prob: float = 0.0  # in addition, drop the image alone
    # weight of the auxiliary goal loss (0: off, the paper's planner). With it, a linear head on the start
    # token's output predicts where the annotation's target object lies in the body frame at the window start
    # (training supervision only: the planner's inputs stay the text and the view; see GOAL_SCALE_M)
    goal_weight: float = 0.0
    # where the goal comes from: "token" -- a linear head on the start token's output; "view" -- the grounding
    # head (:class:`GoalGrounding`): the text asks every patch of the ego view whether it holds the target,
    # and the goal is the attention-weighted mean of the patches' floor positions (learned, initialised to the
    # ego camera's geometry), turned into the body frame with the pose channels
    goal_head: str = "token"
    # feed the view head's goal (gradient stopped) to the token decoder as one more prefix slot (or added to
    # every token in "concat" mode); in training, rows with a target take the true goal instead with
    # probability goal_teacher_prob. The goal is a function of the text and the view only, as for a user.
    goal_input: bool = False
    goal_teacher_prob: float = 0.5
    # with goal_input in "prefix" mode: also add a projection of the goal to every motion token's input, so
    # each step sees the goal directly instead of finding it among the prefix slots; the projection starts at
    # zero (a vector of the goal slot's O(1) scale would drown the 0.02-scale token embeddings at the start)
    goal_every_token: bool = False
    # training only: each input code (not START) is kept with this probability and otherwise replaced by a
    # uniformly drawn code (T2M-GPT's corruption), so the next token must be read from the conditioning, not
    # only continued from the tokens before it; 1.0: off
    token_keep_prob: float = 1.0
    # computation dtype of the dense layers ("bfloat16" on accelerators); parameters, the residual stream, the
    # softmax and the logits stay float32
    dtype: str = "float32"

    def __post_init__(self):
        if self.conditioning not in CONDITIONINGS:
            raise ValueError(f"PlannerConfig.conditioning must be one of {CONDITIONINGS}, got {self.conditioning!r}")
        if self.text_input not in TEXT_INPUTS:
            raise ValueError(f"PlannerConfig.text_input must be one of {TEXT_INPUTS}, got {self.text_input!r}")
        if self.width % self.num_heads:
            raise ValueError(f"PlannerConfig.width {self.width} is not divisible by num_heads {self.num_heads}")
        for name in ("dropout", "cond_drop_prob", "text_drop_prob", "image_drop_prob"):
            p = getattr(self, name)
            if not 0.0 <= p < 1.0:
                raise ValueError(f"PlannerConfig.{name} must be in [0, 1), got {p}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"PlannerConfig.dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.goal_weight < 0:
            raise ValueError(f"PlannerConfig.goal_weight must be >= 0, got {self.goal_weight}")
        if self.goal_head not in GOAL_HEADS:
            raise ValueError(f"PlannerConfig.goal_head must be one of {GOAL_HEADS}, got {self.goal_head!r}")
        if self.goal_patches < 0:
            raise ValueError(f"PlannerConfig.goal_patches must be >= 0, got {self.goal_patches}")
        if self.goal_head == "view":
            n = self.goal_grid_patches
            if math.isqrt(n) ** 2 != n or self.image_dim <= POSE_CHANNELS:
                raise ValueError(
                    f"PlannerConfig.goal_head='view' needs a square patch grid with pose channels, got "
                    f"{n} patches (image_patches={self.image_patches}, goal_patches={self.goal_patches}), "
                    f"image_dim={self.image_dim}"
                )
        if self.goal_input and not self.view_goal:
            raise ValueError("PlannerConfig.goal_input needs goal_head='view' and goal_weight > 0 (the goal it feeds "
                             "is the view head's, trained by the goal loss)")  # fmt: skip
        if self.goal_every_token and not self.goal_input:
            raise ValueError("PlannerConfig.goal_every_token needs goal_input (it adds the fed goal to every token)")
        if not 0.0 < self.token_keep_prob <= 1.0:
            raise ValueError(f"PlannerConfig.token_keep_prob must be in (0, 1], got {self.token_keep_prob}")
        if not 0.0 <= self.goal_teacher_prob <= 1.0:
            raise ValueError(f"PlannerConfig.goal_teacher_prob must be in [0, 1], got {self.goal_teacher_prob}")
        for name in ("num_layers", "num_heads", "width", "mlp_ratio", "codebook_size", "max_tokens", "text_dim",
                     "image_dim", "image_patches", "max_text_tokens"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"PlannerConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def view_goal(self) -> bool:
        """Whether the planner has the view goal head (``goal_head="view"`` with a goal loss)."""
        return self.goal_head == "view" and self.goal_weight > 0

    @property
    def goal_grid_patches(self) -> int:
        """Patches the view goal head scores: its own grid's, else the decoder's."""
        return self.goal_patches or self.image_patches

    @property
    def input_patches(self) -> int:
        """Rows of every image input: the decoder's patches, then the goal head's own."""
        return self.image_patches + self.goal_patches

    @property
    def start_id(self) -> int:
        return self.codebook_size

    @property
    def end_id(self) -> int:
        return self.codebook_size + 1

    @property
    def pad_id(self) -> int:
        return self.codebook_size + 2

    @property
    def vocab_size(self) -> int:
        return self.codebook_size + 3

    @property
    def num_positions(self) -> int:
        """Input positions: the start token and up to ``max_tokens`` codes (the last predicts END)."""
        return self.max_tokens + 1


# ----------------------------------------------------------------------------------------------------- inputs


def check_text(cfg: PlannerConfig, text, text_mask, image, where: str = "planner input") -> None:
    """Raises ValueError naming ``where`` when the conditioning arrays do not fit ``cfg`` (shapes only)."""
    if image.ndim != 3 or image.shape[1:] != (cfg.input_patches, cfg.image_dim):
        raise ValueError(
            f"{where}: image features must be [B, {cfg.input_patches}, {cfg.image_dim}], got {tuple(image.shape)}"
        )
    b = image.shape[0]
    if cfg.text_input == "pooled":
        if text.shape != (b, cfg.text_dim):
            raise ValueError(f"{where}: pooled text must be [{b}, {cfg.text_dim}], got {tuple(text.shape)}")
    else:
        if text.ndim != 3 or text.shape[0] != b or text.shape[2] != cfg.text_dim:
            raise ValueError(f"{where}: text tokens must be [{b}, S, {cfg.text_dim}], got {tuple(text.shape)}")
        if text.shape[1] > cfg.max_text_tokens:
            raise ValueError(
                f"{where}: text has {text.shape[1]} tokens, more than PlannerConfig.max_text_tokens="
                f"{cfg.max_text_tokens}"
            )
        if text_mask is None or tuple(text_mask.shape) != tuple(text.shape[:2]):
            got = None if text_mask is None else tuple(text_mask.shape)
            raise ValueError(f"{where}: text_mask must be [{b}, {text.shape[1]}] with the text tokens, got {got}")


def sample_drop_masks(cfg: PlannerConfig, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """Per-example CFG drop masks (drop_text [B], drop_image [B], bool) drawn from ``key``."""
    u = jax.random.uniform(key, (3, batch))
    both = u[0] < cfg.cond_drop_prob
    return both | (u[1] < cfg.text_drop_prob), both | (u[2] < cfg.image_drop_prob)


# ----------------------------------------------------------------------------------------------------- layers


def _attention_weights(q, k, mask):
    """Softmax attention weights [B, H, Lq, Lk] (float32) of q [B, Lq, H, D], k [B, Lk, H, D]; mask
    [B, Lq, Lk] bool."""
    scale = 1.0 / np.sqrt(q.shape[-1])
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
    s = jnp.where(mask[:, None], s, _NEG)
    return jax.nn.softmax(s, axis=-1)


def _one_query_attention(q, k, v, mask):
    """Attention of one query per row, q [B, 1, H, D], over k/v [B, Lk, H, D] (mask [B, 1, Lk]): the output
    [B, 1, H, D] in v's dtype. The same as :func:`_attention_weights` then the value product, written as
    elementwise products and reductions so that XLA reads the cache where it lies: the batched dots of the
    general path transpose (copy) the whole cache every step, which costs more than the step's other work when
    the cache holds many rows (sampled candidates)."""
    scale = 1.0 / np.sqrt(q.shape[-1])
    s = jnp.sum(q.astype(jnp.float32) * k.astype(jnp.float32), axis=-1) * scale  # [B, Lk, H]
    s = jnp.where(mask[:, 0, :, None], s, _NEG)
    w = jax.nn.softmax(s, axis=1)
    return jnp.sum(w[..., None] * v.astype(jnp.float32), axis=1, keepdims=True).astype(v.dtype)


class SelfAttention(nn.Module):
    num_heads: int
    width: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    def setup(self):
        head = self.width // self.num_heads
        dot = few_row_dot_general  # a decoding step's few rows, one at a time on CPU
        self.qkv = nn.DenseGeneral((3, self.num_heads, head), dtype=self.dtype, dot_general=dot, name="qkv")
        self.out = nn.DenseGeneral(self.width, axis=(-2, -1), dtype=self.dtype, dot_general=dot, name="out")
        self.drop = nn.Dropout(self.dropout)

    def __call__(self, x, mask, deterministic: bool, cache=None):
        """x [B, L, W]; mask [B, L, Lk] bool. Without ``cache`` Lk = L; with ``cache = (k, v, index)`` (k/v
        [B, Lk, H, D], index a scalar) this call's keys/values are written at ``index`` first. Returns the output
        [B, L, W] and (k, v) -- this call's own (no cache) or the updated cache."""
        qkv = self.qkv(x)  # [B, L, 3, H, D]
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if cache is not None:
            ck, cv, index = cache
            k = jax.lax.dynamic_update_slice_in_dim(ck, k, index, axis=1)
            v = jax.lax.dynamic_update_slice_in_dim(cv, v, index, axis=1)
            if x.shape[1] == 1:  # one query (a decoding step): multiply-reduce over the cache in its own layout
                return self.out(_one_query_attention(q, k, v, mask)), (k, v)
        w = _attention_weights(q, k, mask)
        w = self.drop(w, deterministic=deterministic).astype(v.dtype)
        o = jnp.einsum("bhqk,bkhd->bqhd", w, v)
        return self.out(o), (k, v)


class Block(nn.Module):
    num_heads: int
    width: int
    mlp_ratio: int
    dropout: float
    dtype: Any = jnp.float32

    def setup(self):
        self.ln1 = LayerNorm(dtype=self.dtype, name="ln1")
        self.attn = SelfAttention(self.num_heads, self.width, self.dropout, self.dtype, name="attn")
        self.ln2 = LayerNorm(dtype=self.dtype, name="ln2")
        dot = few_row_dot_general
        self.fc1 = nn.Dense(self.width * self.mlp_ratio, dtype=self.dtype, dot_general=dot, name="fc1")
        self.fc2 = nn.Dense(self.width, dtype=self.dtype, dot_general=dot, name="fc2")
        self.drop = nn.Dropout(self.dropout)

    def __call__(self, x, mask, deterministic: bool, cache=None):
        """x [B, L, W] float32 (the residual stream stays float32; the layers compute in ``dtype``)."""
        a, kv = self.attn(self.ln1(x), mask, deterministic, cache)
        x = x + self.drop(a, deterministic=deterministic).astype(jnp.float32)
        h = self.fc2(nn.gelu(self.fc1(self.ln2(x))))
        return x + self.drop(h, deterministic=deterministic).astype(jnp.float32), kv


# ----------------------------------------------------------------------------------------------- goal head


def ego_patch_floor_xz(grid: int, half_width: float = EGO_HALF_WIDTH_M) -> np.ndarray:
    """[grid * grid, 2] float32: the floor point (x, z; metres, the view's frame: +z the image's up, +x its left)
    under the centre of each patch of a row-major ``grid x grid`` patch grid of the ego view."""
    u = ((np.arange(grid) + 0.5) / grid * 2.0 - 1.0) * half_width  # image left -> right, top -> bottom
    rows, cols = np.meshgrid(u, u, indexing="ij")
    return np.stack([-cols, -rows], axis=-1).reshape(-1, 2).astype(np.float32)


def view_to_body(xz, pose):
    """Points [..., 2] of the view's frame to the body frame of the start pose, from the pose channels [..., 4]
    ``sin(h - yaw), cos(h - yaw), dx, dz`` (data/planner_data.py; broadcast against the points):
    ``rotate_y(p - d, -(h - yaw))``."""
    sn, cs = pose[..., 0], pose[..., 1]
    x, z = xz[..., 0] - pose[..., 2], xz[..., 1] - pose[..., 3]
    return jnp.stack([cs * x - sn * z, sn * x + cs * z], axis=-1)


def attention_mode(att, table, start, radius: float, iters: int = GOAL_MODE_ITERS):
    """Mean shift over the patch positions: from ``start`` [B, 2], ``iters`` times the attention-weighted mean of
    the patches ``table`` ([P, 2], or [B, P, 2] a table per row) within ``radius`` of the current point (``att``
    [B, P]); a point with no weight within reach stays. The soft read-out ``att @ table`` lands between two objects
    the attention splits over; this one moves to the mass nearest it, and it equals the soft one where the
    attention lies within ``radius`` of its mean."""
    table = jnp.broadcast_to(table, (att.shape[0], *table.shape[-2:]))

    def step(m, _):
        w = jnp.where(jnp.sum((table - m[:, None]) ** 2, axis=-1) <= radius**2, att, 0.0)  # [B, P]
        total = jnp.sum(w, axis=-1, keepdims=True)
        return jnp.where(total > 0, jnp.einsum("bp,bpd->bd", w, table) / jnp.where(total > 0, total, 1.0), m), None

    return jax.lax.scan(step, start, None, length=iters)[0]


class GoalGrounding(nn.Module):
    """Where the text's target lies, from the text and the ego view alone (``PlannerConfig.goal_head="view"``).

    A query from the text (masked mean of its token states, or the pooled vector) scores every patch's key
    (its feature without the pose channels); the softmax over patches weights the patches' floor positions
    (a learned [P, 2] table initialised to :func:`ego_patch_floor_xz`), and the pose channels turn the point
    from the view's frame into the body frame. Returns (goal [B, 2] in units of GOAL_SCALE_M, attention [B, P]).
    The bottleneck (a dot product per patch, positions shared by all rooms) is what lets it work in rooms it
    never saw: it must recognise the named object in a patch, not remember where a room keeps it.

    ``image`` [B, K, P, D]: K views of each row's start pose (ego views turned by any angles; their pose channels
    say how). The head reads each alone; their attentions, 1 / K each, are pooled over all K x P patches at their
    body-frame floor points, and the goal is the pooled mean (or its mode). Attention [B, K, P]. A view turned by
    360 / K degrees at a time shows every object from K sides and at K places in the image, and the pooled mode
    is where most of them agree (the 60-room CPU recipe's val rooms from random headings, 8 views: the target's
    centre within 0.5 m of the mode for 0.79 / 0.97 of the annotations that must move on the two seeds' worlds,
    against 0.67 / 0.86 from the one view; experiments/generation/goal_views.py)."""

    cfg: PlannerConfig
    width: int = 128
    key_dim: int = 64

    @nn.compact
    def __call__(self, text, text_mask, image, mode_radius: float | None = None):
        c = self.cfg
        text = text.astype(jnp.float32)
        if text.ndim == 3:
            w = text_mask.astype(jnp.float32)[..., None]
            text = jnp.sum(text * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
        one = image.ndim == 3  # one view a row
        views = 1 if one else image.shape[1]
        text = jnp.repeat(text, views, axis=0)  # every view a row of its own
        image = image.reshape(-1, *image.shape[-2:])
        image = (image[:, c.image_patches :] if c.goal_patches else image).astype(jnp.float32)  # the head's grid
        feats, pose = image[..., :-POSE_CHANNELS], image[:, 0, -POSE_CHANNELS:]
        q = nn.Dense(self.key_dim, name="q2")(nn.gelu(nn.Dense(self.width, name="q1")(LayerNorm(name="q_ln")(text))))
        k = nn.Dense(self.key_dim, name="k2")(nn.gelu(nn.Dense(self.width, name="k1")(LayerNorm(name="k_ln")(feats))))
        att = jax.nn.softmax(jnp.einsum("bd,bpd->bp", q, k) / np.sqrt(self.key_dim), axis=-1)
        grid = math.isqrt(c.goal_grid_patches)
        table = self.param("patch_xz", lambda _: jnp.asarray(ego_patch_floor_xz(grid)))
        b, p = att.shape[0] // views, att.shape[1]
        points = view_to_body(table[None], pose[:, None]).reshape(b, views * p, 2)  # every patch, body frame
        pooled = att.reshape(b, views * p) / views
        xz = jnp.einsum("bp,bpd->bd", pooled, points)
        if mode_radius is not None:  # (distances are the same in the view's frame and the body's)
            xz = attention_mode(pooled, points, xz, mode_radius)
        return xz / GOAL_SCALE_M, (att if one else att.reshape(b, views, p))


def goal_features(goal):
    """Fourier features [B, 14] of goals [B, 2] (units of GOAL_SCALE_M)."""
    f = jnp.asarray([1.0, 2.0, 4.0]) * np.pi
    a = goal[..., None] * f[None, None]  # [B, 2, 3]
    return jnp.concatenate([goal, jnp.sin(a).reshape(-1, 6), jnp.cos(a).reshape(-1, 6)], axis=-1)


# ------------------------------------------------------------------------------------------------------ model


class Conditioning(NamedTuple):
    """Projected conditioning: prefix [B, Lp, W] with its key mask [B, Lp] (Lp = 0 in "concat" mode) and the
    per-token additive vector [B, W] ("concat" mode; zeros in "prefix" mode)."""

    prefix: jax.Array
    prefix_mask: jax.Array
    token_add: jax.Array


class MotionPlanner(nn.Module):
    """Causal transformer P(z_i | z_<i, F_text, F_img); see the module docstring for the layout.

    Methods (``apply(..., method=...)``): ``__call__`` (teacher-forced logits), ``condition``, ``prefill`` and
    ``decode_step`` (the KV-cached decoder used by :func:`generate`).
    """

    cfg: PlannerConfig

    def setup(self):
        c = self.cfg
        init = nn.initializers.normal(0.02)
        self.token_embed = nn.Embed(c.vocab_size, c.width, embedding_init=init, name="token_embed")
        self.pos_embed = self.param("pos_embed", init, (c.num_positions, c.width))
        self.text_proj = nn.Dense(c.width, name="text_proj")
        self.image_proj = nn.Dense(c.width, name="image_proj")
        self.null_text = self.param("null_text", init, (c.width,))
        self.null_image = self.param("null_image", init, (c.width,))
        if c.conditioning == "prefix":
            n_text = 1 if c.text_input == "pooled" else c.max_text_tokens
            self.text_pos = self.param("text_pos", init, (n_text, c.width))
            self.image_pos = self.param("image_pos", init, (c.image_patches, c.width))
            self.type_embed = self.param("type_embed", init, (3, c.width))  # text, image, motion token
        dt = jnp.dtype(c.dtype)
        self.blocks = [
            Block(c.num_heads, c.width, c.mlp_ratio, c.dropout, dt, name=f"block{i}") for i in range(c.num_layers)
        ]
        self.ln_f = LayerNorm(dtype=dt, name="ln_f")
        self.head = nn.Dense(c.vocab_size, dtype=dt, dot_general=few_row_dot_general, name="head")
        if c.goal_weight > 0 and c.goal_head == "token":
            self.goal_head = nn.Dense(2, name="goal_head")
        if c.view_goal:
            self.grounding = GoalGrounding(c, name="grounding")
        if c.goal_input:
            self.goal_proj = nn.Dense(c.width, name="goal_proj")
            self.null_goal = self.param("null_goal", init, (c.width,))
            self.goal_slot = self.param("goal_slot", init, (c.width,))  # position + type of the goal's prefix slot
            if c.goal_every_token and c.conditioning == "prefix":
                zeros = nn.initializers.zeros
                self.goal_token_proj = nn.Dense(c.width, kernel_init=zeros, bias_init=zeros, name="goal_token_proj")
        self.drop = nn.Dropout(c.dropout)

    # -- conditioning

    def predict_goal(self, text, text_mask, image, mode_radius: float | None = None):
        """The goal head of a ``goal_head="view"`` planner: (goal [B, 2] body-frame metres, attention [B, P]);
        ``image`` [B, K, P, D]: K views of each start pose pooled (:class:`GoalGrounding`; attention [B, K, P]).
        ``mode_radius`` (m): the point is the attention's mode nearest its mean (:func:`attention_mode`), not the
        mean that training fits (the 60-room CPU recipe's unseen rooms from random headings, radius 1 m: within
        0.5 m of the target's centre 0.80 / 0.82 of the val / test annotations against 0.73 / 0.74)."""
        goal, att = self.grounding(text, text_mask, image, mode_radius)
        return goal * GOAL_SCALE_M, att

    def condition(self, text, text_mask, image, drop_text=None, drop_image=None, goal=None) -> Conditioning:
        """Projects the conditioning; rows with ``drop_text`` / ``drop_image`` (bool [B]) get the null embeddings.

        text: [B, S, text_dim] with text_mask [B, S] bool (text_input="tokens") or [B, text_dim] (pooled);
        image: [B, P, image_dim] patch features; goal (``goal_input`` only): [B, 2] the goal fed to the decoder,
        in units of GOAL_SCALE_M (None: the view head's prediction). A row that drops its text or its image
        drops the goal too (it is derived from both).
        """
        c = self.cfg
        b = image.shape[0]
        drop_text = jnp.zeros((b,), bool) if drop_text is None else drop_text
        drop_image = jnp.zeros((b,), bool) if drop_image is None else drop_image
        goal_vec, goal_add = None, jnp.zeros((b, c.width))
        if c.goal_input:
            if goal is None:
                goal = self.grounding(text, text_mask, image)[0]
            gf = goal_features(jax.lax.stop_gradient(goal))
            dropped = (drop_text | drop_image)[:, None]
            goal_vec = jnp.where(dropped, self.null_goal[None], self.goal_proj(gf))  # [B, W]
            if c.goal_every_token and c.conditioning == "prefix":
                goal_add = jnp.where(dropped, 0.0, self.goal_token_proj(gf))
        img = self.image_proj(image[:, : c.image_patches].astype(jnp.float32))  # [B, P, W] (the decoder's patches)
        txt = self.text_proj(text.astype(jnp.float32))  # [B, S, W] or [B, W]
        if c.text_input == "pooled":
            txt = txt[:, None]
            text_mask = jnp.ones((b, 1), bool)
        else:
            text_mask = text_mask.astype(bool)
        if c.conditioning == "concat":
            wt = text_mask.astype(jnp.float32)[..., None]
            pooled = jnp.sum(txt * wt, axis=1) / jnp.maximum(jnp.sum(wt, axis=1), 1.0)  # masked mean, [B, W]
            t_vec = jnp.where(drop_text[:, None], self.null_text[None], pooled)
            i_vec = jnp.where(drop_image[:, None], self.null_image[None], jnp.mean(img, axis=1))
            add = t_vec + i_vec + (0.0 if goal_vec is None else goal_vec)
            return Conditioning(jnp.zeros((b, 0, c.width)), jnp.zeros((b, 0), bool), add)
        s = txt.shape[1]
        first = (jnp.arange(s) == 0)[None]  # [1, S]
        txt = jnp.where(drop_text[:, None, None], jnp.broadcast_to(self.null_text, txt.shape), txt)
        text_mask = jnp.where(drop_text[:, None], first, text_mask)
        img = jnp.where(drop_image[:, None, None], jnp.broadcast_to(self.null_image, img.shape), img)
        txt = txt + (self.text_pos[:s] + self.type_embed[0][None])[None]
        img = img + (self.image_pos + self.type_embed[1][None])[None]
        parts, masks = [txt, img], [text_mask, jnp.ones(img.shape[:2], bool)]
        if goal_vec is not None:
            parts.append((goal_vec + self.goal_slot[None])[:, None])
            masks.append(jnp.ones((b, 1), bool))
        prefix = jnp.concatenate(parts, axis=1)
        mask = jnp.concatenate(masks, axis=1)
        return Conditioning(prefix, mask, goal_add)

    def _embed_tokens(self, tokens, positions, cond: Conditioning):
        """tokens [B, T] int, positions [T] int -> [B, T, W]."""
        x = self.token_embed(tokens) + self.pos_embed[positions][None] + cond.token_add[:, None]
        if self.cfg.conditioning == "prefix":
            x = x + self.type_embed[2][None, None]
        return x

    def _head(self, x):
        return self.head(self.ln_f(x)).astype(jnp.float32)

    # -- training / full forward

    def __call__(self, tokens_in, text, text_mask, image, *, train: bool = False, drop_text=None, drop_image=None,
                 cond_key=None, return_goal: bool = False, goal=None, goal_mask=None):  # fmt: skip
        """Teacher-forced next-token logits.

        Args:
          tokens_in: [B, T] int32, T <= max_tokens + 1: START followed by the codes (see :func:`teacher_forcing`).
          text, text_mask, image: conditioning, see :meth:`condition`.
          train: enables dropout (rng stream "dropout").
          drop_text, drop_image: explicit CFG drop masks [B] bool (override ``cond_key``).
          cond_key: when given (and no explicit masks), CFG drop masks are drawn from it with the config's
            probabilities (:func:`sample_drop_masks`).
          return_goal: also return the goal head's prediction (needs ``goal_weight > 0``).
          goal, goal_mask: (``goal_input``) [B, 2] metres and [B] bool: rows where ``goal_mask`` is True feed
            ``goal`` to the decoder instead of the head's prediction (teacher goals in training).
        Returns:
          logits [B, T, V] float32; position t predicts token t+1 of the input (the code after it, or END).
          With ``return_goal``, ``(logits, goal)``: goal [B, 2], the target's body-frame (x, z) / GOAL_SCALE_M
          predicted from the start token's output.
        """
        c = self.cfg
        b, t = tokens_in.shape
        if t > c.num_positions:
            raise ValueError(f"MotionPlanner: {t} input tokens, more than max_tokens + 1 = {c.num_positions}")
        if cond_key is not None and drop_text is None and drop_image is None:
            drop_text, drop_image = sample_drop_masks(c, cond_key, b)
        pred = self.grounding(text, text_mask, image)[0] if c.view_goal else None
        fed = pred
        if c.goal_input and goal is not None:
            fed = jnp.where(jnp.asarray(goal_mask, bool)[:, None], jnp.asarray(goal, jnp.float32) / GOAL_SCALE_M, pred)
        cond = self.condition(text, text_mask, image, drop_text, drop_image, goal=fed if c.goal_input else None)
        x = self._embed_tokens(tokens_in, jnp.arange(t), cond)
        x = jnp.concatenate([cond.prefix, x], axis=1)  # [B, Lp + T, W]
        x = self.drop(x, deterministic=not train)
        lp = cond.prefix.shape[1]
        n = lp + t
        key_valid = jnp.concatenate([cond.prefix_mask, jnp.ones((b, t), bool)], axis=1)  # [B, n]
        q_idx, k_idx = np.arange(n)[:, None], np.arange(n)[None, :]
        allowed = jnp.asarray((k_idx < lp) | (k_idx <= q_idx))  # prefix keys: all; token keys: causal
        mask = allowed[None] & key_valid[:, None, :]  # [B, n, n]
        for blk in self.blocks:
            x, _ = blk(x, mask, not train)
        logits = self._head(x[:, lp:])
        if not return_goal:
            return logits
        if c.goal_weight <= 0:
            raise ValueError("MotionPlanner: return_goal needs PlannerConfig.goal_weight > 0 (no goal head)")
        if c.goal_head == "view":
            return logits, pred
        return logits, self.goal_head(self.ln_f(x[:, lp]).astype(jnp.float32))

    # -- KV-cached decoding

    def prefill(self, cond: Conditioning):
        """Keys/values of the prefix per layer: tuple of (k, v) [B, Lp, H, D] (empty in "concat" mode)."""
        x, pm = cond.prefix, cond.prefix_mask
        mask = jnp.broadcast_to(pm[:, None, :], (x.shape[0], x.shape[1], x.shape[1]))
        kvs = []
        for blk in self.blocks:
            x, kv = blk(x, mask, True)
            kvs.append(kv)
        return tuple(kvs)

    def decode_step(self, token, position, cache, key_mask, cond: Conditioning):
        """One decoding step: token [B] at input position ``position`` (scalar int; cache slot Lp + position).

        cache: tuple over layers of (k, v) [B, Lp + N, H, D]; key_mask [B, Lp + N] bool (valid prefix slots and
        the token slots <= position). Returns the logits [B, V] and the updated cache.
        """
        lp = cond.prefix.shape[1]
        x = self._embed_tokens(token[:, None], position[None], cond)  # [B, 1, W]
        mask = key_mask[:, None, :]
        new = []
        for blk, (k, v) in zip(self.blocks, cache):
            x, kv = blk(x, mask, True, (k, v, lp + position))
            new.append(kv)
        return self._head(x)[:, 0], tuple(new)


# --------------------------------------------------------------------------------------------------- training


def teacher_forcing(tokens, cfg: PlannerConfig):
    """Inputs, targets and weights for teacher forcing from code sequences.

    Args:
      tokens: [B, n] int32, n <= max_tokens: codes in [0, K) followed by END or PAD (any id >= K) for shorter
        sequences; everything after the first non-code entry is ignored.
    Returns:
      inputs [B, n+1] (START, codes...), targets [B, n+1] (codes..., END at the sequence's length, PAD after),
      weights [B, n+1] float32 (1 up to and including the END target, 0 after), lengths [B] int32.
    """
    tokens = jnp.asarray(tokens, jnp.int32)
    b, n = tokens.shape
    if n > cfg.max_tokens:
        raise ValueError(f"planner batch: {n} tokens per sequence, more than PlannerConfig.max_tokens={cfg.max_tokens}")
    is_code = (tokens >= 0) & (tokens < cfg.codebook_size)
    lengths = jnp.sum(jnp.cumprod(is_code.astype(jnp.int32), axis=1), axis=1)  # leading codes
    pos = jnp.arange(n + 1)[None]  # [1, n+1]
    padded = jnp.concatenate([tokens, jnp.full((b, 1), cfg.pad_id, jnp.int32)], axis=1)
    len_c = lengths[:, None]
    targets = jnp.where(pos < len_c, padded, jnp.where(pos == len_c, cfg.end_id, cfg.pad_id))
    inputs = jnp.concatenate([jnp.full((b, 1), cfg.start_id, jnp.int32), targets[:, :-1]], axis=1)
    weights = (pos <= len_c).astype(jnp.float32)
    return inputs, targets, weights, lengths


def corrupt_tokens(inputs, key: jax.Array, cfg: PlannerConfig):
    """Teacher-forcing inputs [B, T] with each code (ids < K; START, END and PAD stay) kept with probability
    ``cfg.token_keep_prob`` and otherwise replaced by a code drawn uniformly from [0, K); targets are unchanged."""
    if cfg.token_keep_prob >= 1.0:
        return inputs
    k_keep, k_code = jax.random.split(key)
    keep = jax.random.uniform(k_keep, inputs.shape) < cfg.token_keep_prob
    random = jax.random.randint(k_code, inputs.shape, 0, cfg.codebook_size, dtype=inputs.dtype)
    return jnp.where(keep | (inputs >= cfg.codebook_size), inputs, random)


def planner_loss(logits, targets, weights):
    """Mean cross-entropy (nats per weighted target) and accuracy; logits [B, T, V], targets/weights [B, T]."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    total = jnp.maximum(jnp.sum(weights), 1.0)
    loss = jnp.sum(nll * weights) / total
    acc = jnp.sum((jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32) * weights) / total
    return loss, {"loss": loss, "accuracy": acc, "perplexity": jnp.exp(loss)}


# --------------------------------------------------------------------------------------------------- sampling


class Plan(NamedTuple):
    """Sampled plan: tokens [B, N] int32 (codes; END after the last code, PAD after END), lengths [B] int32
    (codes before END), logits [B, N, V] float32 guided logits before temperature/top-k (None unless asked)."""

    tokens: jax.Array
    lengths: jax.Array
    logits: Any = None


def generate(model: MotionPlanner, params, text, image, key, *, text_mask=None, num_tokens: int | None = None,
             guidance_scale: float | None = None, temperature: float = 1.0, top_k: int | None = None,
             greedy: bool = True, allow_end: bool = True, uncond: str = "all",
             return_logits: bool = False, prefix_tokens=None, goal=None, repeat: int = 1,
             greedy_first: bool = False, trim_text: bool = True, uncond_cache: dict | None = None) -> Plan:  # fmt: skip
    """Samples motion tokens autoregressively with a KV cache (one compiled program per shape).

    Args:
      model, params: the planner and its ``params`` (the dict under "params", or the full variables).
      text: [B, S, text_dim] (with text_mask [B, S]) or [B, text_dim] pooled, per the config's text_input.
      image: [B, P, image_dim] BEV patch features.
      key: PRNG key for sampling (unused when greedy).
      num_tokens: tokens to produce (<= max_tokens + 1; default max_tokens).
      guidance_scale: None = conditional model only; s = classifier-free guidance
        ``uncond + s * (cond - uncond)`` in one stacked batch (s = 1: conditional, s = 0: unconditional).
      temperature, top_k: sampling controls (ignored when greedy); START and PAD are never sampled.
      greedy: argmax decoding (the paper).
      allow_end: False forbids END, so exactly ``num_tokens`` codes are produced.
      uncond: what the unconditional branch drops: "all" (text and image), "text" or "image".
      return_logits: also return the guided logits.
      prefix_tokens: [B, m] int codes (m < num_tokens) that the first m tokens are forced to, the rest sampled
        after them (continuing a motion from its last tokens); m is traced, so it does not recompile.
      goal: (``goal_input`` planners) [B, 2] body-frame metres fed to the decoder instead of the view head's
        prediction -- a diagnostic (the true target: how well the decoder walks to a goal it is told).
      repeat: plans each input row this many times (output rows ``b * repeat`` to ``b * repeat + repeat - 1``
        from input row ``b``; ``prefix_tokens`` and ``goal`` are per input row). The conditioning, the goal head
        and the prefix's keys and values are computed once per input row and shared; sampled rows differ.
      greedy_first: (``repeat`` > 1, sampling) the first of each input row's ``repeat`` plans is the greedy
        one, the other ``repeat - 1`` are those that ``repeat=repeat - 1`` samples with the same key (equal
        tokens, to float32 rounding of the logits): the greedy plan and the sampled ones in one call, which
        reads the weights once per token for all of them instead of once per call.
      trim_text: (token text) drops the text slots after the last valid one of every row before the prefix,
        keeping a power of two of them (at least 8, so that few shapes compile). Exact: a masked slot is never
        attended, so the plan is the same as with every slot (equal tokens, logits to float32 rounding), and
        the prefill runs on fewer slots. False keeps them all (a baseline; inside ``jax.jit`` nothing is trimmed).
      uncond_cache: (guidance with ``uncond="all"``) a dict that keeps the unconditional branch's conditioning and
        prefix keys/values between calls. That branch drops the text, the view and the goal, so its prefix
        depends on the parameters and the input shapes only: a call finds it here under its shapes (or computes
        and stores it) and prefills only the conditional rows, half of the prefill. The plans are the same as
        without it (equal tokens, logits to float32 rounding). One dict per parameter set: it is not keyed by
        the parameters.
    """
    cfg = model.cfg
    num_tokens = cfg.max_tokens if num_tokens is None else int(num_tokens)
    if not 1 <= num_tokens <= cfg.num_positions:
        raise ValueError(f"generate: num_tokens must be in [1, {cfg.num_positions}], got {num_tokens}")
    if uncond not in UNCOND_MODES:
        raise ValueError(f"generate: uncond must be one of {UNCOND_MODES}, got {uncond!r}")
    if top_k is not None and not 1 <= top_k <= cfg.vocab_size:
        raise ValueError(f"generate: top_k must be in [1, {cfg.vocab_size}], got {top_k}")
    if int(repeat) < 1:
        raise ValueError(f"generate: repeat must be >= 1, got {repeat}")
    if greedy_first and (greedy or int(repeat) < 2):
        raise ValueError("generate: greedy_first needs sampling (greedy=False) and repeat >= 2")
    text, image = jnp.asarray(text), jnp.asarray(image)
    if cfg.text_input == "tokens" and text_mask is None:
        raise ValueError("generate: text_mask is required with text_input='tokens'")
    text_mask = jnp.ones(text.shape[:1], bool) if text_mask is None else jnp.asarray(text_mask, bool)
    check_text(cfg, text, text_mask if cfg.text_input == "tokens" else None, image, "generate")
    if trim_text and cfg.text_input == "tokens" and not isinstance(text_mask, jax.core.Tracer):
        s = text_slots(np.asarray(text_mask))
        text, text_mask = text[:, :s], text_mask[:, :s]
    variables = params if "params" in params else {"params": params}
    guided = guidance_scale is not None
    scale = jnp.asarray(1.0 if guidance_scale is None else guidance_scale, jnp.float32)
    forced = jnp.zeros((image.shape[0], num_tokens), jnp.int32)
    n_forced = jnp.zeros((), jnp.int32)
    if prefix_tokens is not None:
        p = jnp.asarray(prefix_tokens, jnp.int32)
        if p.ndim != 2 or p.shape[0] != image.shape[0] or p.shape[1] >= num_tokens:
            raise ValueError(f"generate: prefix_tokens must be [B, m] with m < {num_tokens}, got {p.shape}")
        forced, n_forced = forced.at[:, : p.shape[1]].set(p), jnp.asarray(p.shape[1], jnp.int32)
    if goal is not None:
        if not cfg.goal_input:
            raise ValueError("generate: goal is an input of goal_input planners only")
        goal = jnp.asarray(goal, jnp.float32).reshape(image.shape[0], 2) / GOAL_SCALE_M
    null = None
    if uncond_cache is not None:
        if not guided or uncond != "all":
            raise ValueError("generate: uncond_cache keeps the prefix of guidance with uncond='all' only")
        shapes = (text.shape[1:], text_mask.shape[1:], image.shape[1:])
        if shapes not in uncond_cache:
            uncond_cache[shapes] = _null_prefix(model, variables, text[:1], text_mask[:1], image[:1])
        null = uncond_cache[shapes]
    return _planner_decode(
        model, variables, text, text_mask, image, key, scale, jnp.asarray(temperature, jnp.float32), forced,
        n_forced, goal, null, num_tokens=num_tokens, guided=guided, uncond=uncond, top_k=top_k, greedy=greedy,
        allow_end=allow_end, return_logits=return_logits, repeat=int(repeat), greedy_first=bool(greedy_first),
    )  # fmt: skip


@partial(jax.jit, static_argnames="model")
def _null_prefix(model, variables, text, text_mask, image):
    """The unconditional branch of guidance (text, view and goal dropped) for inputs of these shapes (their
    values are not used): (its :class:`Conditioning`, one row, and the prefix keys/values)."""
    cfg = model.cfg
    on = jnp.ones((1,), bool)
    tm = text_mask if cfg.text_input == "tokens" else None
    cond = model.apply(variables, text, tm, image, on, on, None, method=MotionPlanner.condition)
    return cond, model.apply(variables, cond, method=MotionPlanner.prefill)


def text_slots(text_mask: np.ndarray, least: int = 8) -> int:
    """How many leading text slots :func:`generate` keeps of ``text_mask`` [B, S]: the smallest power of two (at
    least ``least``, at most S) that holds every row's last valid slot."""
    s = text_mask.shape[1]
    valid = np.flatnonzero(np.any(text_mask, axis=0))
    need = int(valid[-1]) + 1 if valid.size else 1
    return min(s, max(least, 1 << (need - 1).bit_length()))


@partial(
    jax.jit,
    static_argnames=("model", "num_tokens", "guided", "uncond", "top_k", "greedy", "allow_end", "return_logits",
                     "repeat", "greedy_first"),
)  # fmt: skip
def _planner_decode(model, variables, text, text_mask, image, key, scale, temperature, forced, n_forced, goal, null,
                    *, num_tokens, guided, uncond, top_k, greedy, allow_end, return_logits, repeat,
                    greedy_first):  # fmt: skip
    cfg = model.cfg
    b = image.shape[0]
    drop_text = drop_image = None
    if null is None and guided:  # rows [0, B): conditional, [B, 2B): unconditional
        stack = lambda a: jnp.concatenate([a, a], axis=0)  # noqa: E731
        text, text_mask, image = stack(text), stack(text_mask), stack(image)
        goal = None if goal is None else stack(goal)
        off, on = jnp.zeros((b,), bool), jnp.ones((b,), bool)
        drop_text = jnp.concatenate([off, on if uncond in ("all", "text") else off])
        drop_image = jnp.concatenate([off, on if uncond in ("all", "image") else off])
    tm = text_mask if cfg.text_input == "tokens" else None
    cond = model.apply(variables, text, tm, image, drop_text, drop_image, goal, method=MotionPlanner.condition)
    prefix_kv = model.apply(variables, cond, method=MotionPlanner.prefill)
    if null is not None:  # the unconditional rows' prefix, given (uncond_cache): only the conditional rows prefilled
        below = lambda a, n: jnp.concatenate([a, jnp.broadcast_to(n, (b, *n.shape[1:]))])  # noqa: E731
        cond, prefix_kv = jax.tree.map(below, (cond, prefix_kv), null)
    if repeat > 1:  # share the conditioning: [G * B, ...] -> [G * B * repeat, ...], each row `repeat` times
        groups = 2 if guided else 1

        def rep(a):
            out = jnp.repeat(a.reshape(groups, b, *a.shape[1:]), repeat, axis=1)
            return out.reshape(a.shape[0] * repeat, *a.shape[1:])  # (not -1: a "concat" prefix has 0 slots)

        cond, prefix_kv = jax.tree.map(rep, (cond, prefix_kv))
        forced = jnp.repeat(forced, repeat, axis=0)
        b *= repeat
    rows = cond.prefix.shape[0]
    head = cfg.width // cfg.num_heads
    empty = jnp.zeros((rows, num_tokens, cfg.num_heads, head), jnp.dtype(cfg.dtype))
    cache = tuple((jnp.concatenate([k, empty], axis=1), jnp.concatenate([v, empty], axis=1)) for k, v in prefix_kv)

    banned = np.zeros((cfg.vocab_size,), bool)
    banned[[cfg.start_id, cfg.pad_id]] = True
    if not allow_end:
        banned[cfg.end_id] = True
    banned = jnp.asarray(banned)

    def step(carry, t):
        cache, tok_in, done = carry
        seen = jnp.broadcast_to(jnp.arange(num_tokens) <= t, (rows, num_tokens))
        key_mask = jnp.concatenate([cond.prefix_mask, seen], axis=1)
        inp = jnp.concatenate([tok_in, tok_in]) if guided else tok_in
        logits, cache = model.apply(variables, inp, t, cache, key_mask, cond, method=MotionPlanner.decode_step)
        if guided:
            c, u = logits[:b], logits[b:]
            logits = u + scale * (c - u)
        masked = jnp.where(banned[None], -jnp.inf, logits)
        if greedy:
            nxt = jnp.argmax(masked, axis=-1).astype(jnp.int32)
        else:
            z = masked / jnp.maximum(temperature, 1e-6)
            if top_k is not None:
                kth = jax.lax.top_k(z, top_k)[0][:, -1:]
                z = jnp.where(z < kth, -jnp.inf, z)
            if greedy_first:  # the rows after each group's first are sampled as a call without it would
                sampled = np.flatnonzero(np.arange(b) % repeat)
                drawn = jax.random.categorical(jax.random.fold_in(key, t), z[sampled], axis=-1).astype(jnp.int32)
                nxt = jnp.argmax(masked, axis=-1).astype(jnp.int32).at[sampled].set(drawn)
            else:
                nxt = jax.random.categorical(jax.random.fold_in(key, t), z, axis=-1).astype(jnp.int32)
        nxt = jnp.where(t < n_forced, forced[:, t], nxt)
        nxt = jnp.where(done, cfg.pad_id, nxt)
        done = done | (nxt == cfg.end_id)
        return (cache, nxt, done), (nxt, logits if return_logits else None)

    start = jnp.full((b,), cfg.start_id, jnp.int32)
    init = (cache, start, jnp.zeros((b,), bool))
    _, (tokens, logits) = jax.lax.scan(step, init, jnp.arange(num_tokens))
    tokens = tokens.T  # [B, N]
    is_code = tokens < cfg.codebook_size
    lengths = jnp.sum(jnp.cumprod(is_code.astype(jnp.int32), axis=1), axis=1)
    return Plan(tokens, lengths, None if logits is None else jnp.swapaxes(logits, 0, 1))
