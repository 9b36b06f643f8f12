"""Training the text-motion evaluator (a :class:`~scemos_jax.training.state.Stage`).

Batches are the :class:`~scemos_jax.data.segments.SegmentLoader` dicts; the step reads ``features`` [B, L, 268]
(normalised), ``frames`` [B, L] bool, ``text`` [B] int32 and ``mask`` [B] bool. The texts' frozen token states
live in the context, on the device, and are gathered by index inside the step (no host copy per batch)::

    {"text_tokens": float32 [T, S, Ct], "text_mask": bool [T, S]}     (T = len(Dataset.texts))

Loss: :func:`~scemos_jax.models.evaluator.contrastive_loss` (symmetric InfoNCE, same-text pairs not negatives).
RNG: the step folds ``state.step`` into the base key and uses the "dropout" stream.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from scemos_jax import motion
from scemos_jax.models.evaluator import EvaluatorConfig, TextMotionEvaluator, contrastive_loss
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.state import TrainState

STREAMS = {"dropout": 1}


def evaluator_context(text_cache) -> dict:
    """The step's context from a :class:`~scemos_jax.features.cache.TextCache` (row i = Dataset.texts[i])."""
    return {"text_tokens": jnp.asarray(np.asarray(text_cache.tokens, np.float32)),
            "text_mask": jnp.asarray(np.asarray(text_cache.mask, bool))}  # fmt: skip


def _check(batch: dict, context, cfg: EvaluatorConfig) -> None:
    f = batch.get("features")
    if f is None or f.ndim != 3 or f.shape[-1] != motion.FEATURE_DIM or f.shape[1] > cfg.max_frames:
        got = None if f is None else tuple(f.shape)
        raise ValueError(
            f"evaluator batch needs 'features' [B, L <= {cfg.max_frames}, {motion.FEATURE_DIM}] (SegmentLoader), "
            f"got {got}"
        )
    for k in ("frames", "text"):
        if k not in batch:
            raise ValueError(f"evaluator batch needs {k!r} (SegmentLoader)")
    if not isinstance(context, dict) or "text_tokens" not in context or "text_mask" not in context:
        raise ValueError("evaluator context needs {'text_tokens', 'text_mask'} (use evaluator_context(text_cache))")


class EvaluatorStage:
    """Pure functions to train and apply the evaluator; holds only static settings."""

    name = "evaluator"

    def __init__(self, cfg: EvaluatorConfig | None = None, optim: OptimConfig | None = None):
        self.cfg = EvaluatorConfig() if cfg is None else cfg
        self.optim = OptimConfig.cosine(lr=5e-4, warmup_steps=100, total_steps=5000) if optim is None else optim
        self.model = TextMotionEvaluator(self.cfg)

    def init_state(self, key: jax.Array, batch: dict, context: dict) -> TrainState:
        _check(batch, context, self.cfg)
        f = jnp.zeros((1, batch["features"].shape[1], motion.FEATURE_DIM), jnp.float32)
        fr = jnp.ones((1, batch["features"].shape[1]), bool)
        tok, tm = context["text_tokens"][:1], context["text_mask"][:1]
        params = jax.jit(lambda k: self.model.init({"params": k}, f, fr, tok, tm))(key)["params"]
        return TrainState.create(params, self.optim.make())

    def _loss(self, params, batch, context, train: bool, key=None):
        tid = jnp.asarray(batch["text"], jnp.int32)
        tokens = jnp.take(context["text_tokens"], tid, axis=0)
        tmask = jnp.take(context["text_mask"], tid, axis=0)
        rngs = {"dropout": key} if train else None
        m, t, scale = self.model.apply({"params": params}, jnp.asarray(batch["features"], jnp.float32),
                                       jnp.asarray(batch["frames"], bool), tokens, tmask, train, rngs=rngs)  # fmt: skip
        return contrastive_loss(m, t, scale, tid, batch.get("mask"))

    def train_step(self, state: TrainState, batch: dict, key: jax.Array, context: dict):
        """One optimisation step; pure and jittable."""
        _check(batch, context, self.cfg)
        key = jax.random.fold_in(jax.random.fold_in(key, state.step), STREAMS["dropout"])
        (_, metrics), grads = jax.value_and_grad(lambda p: self._loss(p, batch, context, True, key), has_aux=True)(
            state.params
        )
        with jax.numpy_dtype_promotion("standard"):  # optax's bias correction (see refiner_stage)
            new_state = state.apply_gradients(grads)
        metrics = {**metrics, "grad_norm": optax.tree.norm(grads),
                   "lr": jnp.asarray(self.optim.schedule()(state.step), jnp.float32)}  # fmt: skip
        return new_state, metrics

    def eval_step(self, params, batch: dict, context: dict) -> dict:
        """Loss terms without dropout (jittable)."""
        _check(batch, context, self.cfg)
        return self._loss(params, batch, context, False)[1]

    def embed_motion(self, params, features, frames):
        """Unit motion embeddings [B, E] of normalised features [B, L, 268] with frame masks [B, L]."""
        return self.model.apply({"params": params}, jnp.asarray(features, jnp.float32), jnp.asarray(frames, bool),
                                method=TextMotionEvaluator.embed_motion)  # fmt: skip

    def embed_text(self, params, tokens, mask):
        """Unit text embeddings [B, E] of frozen token states [B, S, Ct] with masks [B, S]."""
        return self.model.apply({"params": params}, jnp.asarray(tokens, jnp.float32), jnp.asarray(mask, bool),
                                method=TextMotionEvaluator.embed_text)  # fmt: skip
