"""Stage 1: training the geometry-grounded motion tokenizer (a :class:`~scemos_jax.training.state.Stage`).

Batches are the :class:`~scemos_jax.data.windows.WindowLoader` dicts (``features`` normalised [B, N, 268],
``start`` [B, 3], ``scene`` [B], ``mask`` [B]). The context is a pytree the step reads::

    {"rasters": RasterStack | None, "occupancy": OccupancyStack | None, "norm_mean": [268], "norm_std": [268]}

(:meth:`TokenizerStage.make_context` builds it). Inside the jitted step, each token's scene cue is sampled from
the ground-truth root at the last frame of the previous token (:func:`~scemos_jax.models.tokenizer.token_cue_points`):
features are denormalised with the context's statistics, the root path decoded and moved to the world with the
window's start pose, and the heightmap (or occupancy) read from the context's stacks.

State: ``TrainState.params`` holds the tokenizer's parameters; ``TrainState.model_state`` is
``{"vq": {"quantizer": {"codebook", "ema_count", "ema_sum", "initialized"}}}`` (the quantiser's collection,
nested by module path), updated by every train step and checkpointed with the rest.

RNG: ``key`` is the run's base key; the step folds in ``state.step`` and derives the named streams
``"dropout"`` and ``"vq_reset"`` from it, so a resumed run draws the same numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from scemos_jax import motion
from scemos_jax.models.tokenizer import (
    MotionTokenizer,
    TokenizerConfig,
    check_context,
    denormalize,
    sample_scene_cue,
    token_cue_points,
    tokenizer_loss,
)
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.state import TrainState

STREAMS = {"dropout": 1, "vq_reset": 2}  # named RNG streams, folded into the per-step key


class TokenizerStage:
    """Pure functions to train and use the tokenizer; holds only static settings (safe to close over in jit)."""

    name = "tokenizer"

    def __init__(self, cfg: TokenizerConfig, normalizer: motion.Normalizer | None = None, optim: OptimConfig = None):
        self.cfg = cfg
        self.normalizer = normalizer
        self.optim = OptimConfig() if optim is None else optim
        self.model = MotionTokenizer(cfg)

    def make_context(self, rasters=None, occupancy=None, normalizer: motion.Normalizer | None = None) -> dict:
        """The step's context from the dataset's stacks and the normaliser (default: the one given at init)."""
        norm = normalizer or self.normalizer
        if norm is None:
            raise ValueError("TokenizerStage.make_context needs a Normalizer (none given here or at init)")
        ctx = {
            "rasters": rasters,
            "occupancy": occupancy,
            "norm_mean": jnp.asarray(np.asarray(norm.mean, np.float32)),
            "norm_std": jnp.asarray(np.asarray(norm.std, np.float32)),
        }
        check_context(self.cfg, ctx)
        return ctx

    def _check_batch(self, batch: dict) -> None:
        f = batch.get("features")
        c = self.cfg
        if f is None or tuple(f.shape[1:]) != (c.window, c.feature_dim):
            raise ValueError(
                f"tokenizer batch needs 'features' [B, {c.window}, {c.feature_dim}], "
                f"got {None if f is None else tuple(f.shape)}"
            )
        for k in ("start", "scene"):
            if k not in batch:
                raise ValueError(f"tokenizer batch needs {k!r} (WindowLoader batches have it)")

    def scene_cue(self, batch: dict, context: dict):
        """Per-token cues [B, n, *cue_shape] from the ground-truth roots of the batch (None for scene="none")."""
        if self.cfg.scene == "none":
            return None
        raw = denormalize(jnp.asarray(batch["features"]), context["norm_mean"], context["norm_std"])
        xz, heading = token_cue_points(raw, jnp.asarray(batch["start"]), self.cfg.frames_per_token)
        return sample_scene_cue(self.cfg, context, batch["scene"], xz, heading)

    def init_state(self, key: jax.Array, batch: dict, context: dict) -> TrainState:
        """Fresh parameters and VQ state (codebook not yet initialised: the first train step copies batch
        vectors into it)."""
        check_context(self.cfg, context)
        self._check_batch(batch)
        b = batch["features"].shape[0]
        feats = jnp.zeros((b, self.cfg.window, self.cfg.feature_dim), jnp.float32)
        cue = None if self.cfg.scene == "none" else jnp.zeros((b, self.cfg.num_tokens, *self.cfg.cue_shape))
        variables = jax.jit(lambda k: self.model.init({"params": k}, feats, cue))(key)
        params = variables["params"]
        model_state = {k: v for k, v in variables.items() if k != "params"}
        return TrainState.create(params, self.optim.make(), model_state)

    def train_step(self, state: TrainState, batch: dict, key: jax.Array, context: dict) -> tuple[TrainState, dict]:
        """One optimisation step; pure and jittable. Returns the new state and scalar metrics."""
        self._check_batch(batch)
        key = jax.random.fold_in(key, state.step)
        rngs = {name: jax.random.fold_in(key, i) for name, i in STREAMS.items()}
        feats = jnp.asarray(batch["features"], jnp.float32)
        mask = batch.get("mask")
        mask = jnp.ones(feats.shape[:1], jnp.bool_) if mask is None else jnp.asarray(mask)
        cue = self.scene_cue(batch, context)
        mean, std = context["norm_mean"], context["norm_std"]

        def loss_fn(params):
            (recon, aux), new_vars = self.model.apply(
                {"params": params, **state.model_state}, feats, cue, train=True, mask=mask, rngs=rngs,
                mutable=["vq"],
            )  # fmt: skip
            loss, parts = tokenizer_loss(self.cfg, recon, feats, aux["commitment"], mask, mean, std)
            return loss, (parts, aux, new_vars, recon)

        (loss, (parts, aux, new_vars, recon)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        new_state = state.apply_gradients(grads, model_state={**state.model_state, **new_vars})
        metrics = {
            "loss": loss,
            **parts,
            "perplexity": aux["perplexity"],
            "usage": aux["usage"],
            "codes_reset": aux["num_reset"].astype(jnp.float32),
            "grad_norm": optax.tree.norm(grads),
            "mpjpe_mm": _mpjpe_mm(recon, feats, mean, std, mask),
        }
        return new_state, metrics

    def eval_step(self, state: TrainState, batch: dict, context: dict) -> dict:
        """Reconstruction through the codebook, no state update; cues from the ground-truth roots.

        Returns ``features`` [B, N, D] (normalised), ``features_raw`` (denormalised), ``indices`` [B, n] and
        ``positions`` [B, N, J, 3] (window frame, metres) of the reconstruction. Jittable.
        """
        self._check_batch(batch)
        feats = jnp.asarray(batch["features"], jnp.float32)
        variables = {"params": state.params, **state.model_state}
        recon, aux = self.model.apply(variables, feats, self.scene_cue(batch, context), train=False)
        raw = denormalize(recon, context["norm_mean"], context["norm_std"])
        return {
            "features": recon,
            "features_raw": raw,
            "indices": aux["indices"],
            "positions": motion.decode_positions(raw),
        }

    def encode_tokens(self, state: TrainState, batch: dict, context: dict) -> jax.Array:
        """Token indices [B, n] (int32) of the batch's motion (the encoder does not see the scene). Jittable."""
        del context  # the encoder is scene-agnostic; kept for a uniform signature
        feats = jnp.asarray(batch["features"], jnp.float32)
        variables = {"params": state.params, **state.model_state}
        return self.model.apply(variables, feats, method=MotionTokenizer.tokenize)

    def decode_tokens(self, state: TrainState, indices, cue=None) -> jax.Array:
        """Normalised features [B, n * 2**down, D] of token indices [B, n] and cues [B, n, *cue_shape]."""
        variables = {"params": state.params, **state.model_state}
        return self.model.apply(variables, jnp.asarray(indices, jnp.int32), cue, method=MotionTokenizer.decode_indices)

    def decode_stream(self, state: TrainState, indices, cue, states):
        """The next tokens [B, m] of a stream: (normalised features [B, m * 2**down, D], new decoder states);
        start from ``decoder_stream_state(cfg, B)`` (scemos_jax/models/tokenizer.py)."""
        variables = {"params": state.params, **state.model_state}
        return self.model.apply(variables, jnp.asarray(indices, jnp.int32), cue, states,
                                method=MotionTokenizer.decode_stream)  # fmt: skip


def _mpjpe_mm(recon, target, mean, std, mask):
    """Mean per-joint position error (mm) of decoded window-frame joints (root path included), valid rows."""
    p = motion.decode_positions(denormalize(recon, mean, std))
    t = motion.decode_positions(denormalize(target, mean, std))
    err = jnp.mean(jnp.linalg.norm(p - t, axis=-1), axis=(-2, -1))  # [B]
    w = mask.astype(jnp.float32)
    return 1000.0 * jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
