"""Stage 3: training the trajectory refiner (a :class:`~scemos_jax.training.state.Stage`).

Batches are the :class:`~scemos_jax.data.windows.WindowLoader` dicts; the step reads ``features`` [B, N, 268]
float32 (normalised with the dataset's train statistics) and ``mask`` [B] bool (optional; False rows are
padding), and ignores the rest. Input: ``features[..., motion.LOCAL]``; target: ``features[..., motion.ROOT]``.

The context holds the normaliser's statistics, which the loss needs to work in metres
(:func:`refiner_context`)::

    {"norm_mean": float32 [268], "norm_std": float32 [268]}

RNG: ``key`` is the run's base key; the step folds in ``state.step`` and derives the "dropout" stream (dropout
and input noise) from it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from scemos_jax import motion
from scemos_jax.models.refiner import RefinerConfig, TrajectoryRefiner, trajectory_loss
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.state import TrainState

STREAMS = {"dropout": 1}


def refiner_context(normalizer: motion.Normalizer) -> dict:
    """The step's context from the dataset's :class:`~scemos_jax.motion.Normalizer`."""
    mean, std = np.asarray(normalizer.mean, np.float32), np.asarray(normalizer.std, np.float32)
    if mean.shape != (motion.FEATURE_DIM,) or std.shape != (motion.FEATURE_DIM,):
        raise ValueError(f"refiner_context: normaliser must be [{motion.FEATURE_DIM}], got {mean.shape}, {std.shape}")
    return {"norm_mean": jnp.asarray(mean), "norm_std": jnp.asarray(std)}


def _check(batch: dict, context) -> None:
    f = batch.get("features")
    if f is None or f.ndim != 3 or f.shape[-1] != motion.FEATURE_DIM:
        got = None if f is None else tuple(f.shape)
        raise ValueError(f"refiner batch needs 'features' [B, N, {motion.FEATURE_DIM}] (WindowLoader), got {got}")
    if f.shape[1] < 2:
        raise ValueError(f"refiner batch: windows need >= 2 frames, got {f.shape[1]}")
    if not isinstance(context, dict) or "norm_mean" not in context or "norm_std" not in context:
        raise ValueError("refiner context needs {'norm_mean', 'norm_std'} (use refiner_context(normalizer))")


class RefinerStage:
    """Pure functions to train the refiner; holds only static settings (safe to close over in jit)."""

    name = "refiner"

    def __init__(self, cfg: RefinerConfig | None = None, optim: OptimConfig | None = None):
        self.cfg = RefinerConfig() if cfg is None else cfg
        self.optim = OptimConfig.cosine(lr=1e-3, warmup_steps=200, total_steps=20_000) if optim is None else optim
        self.model = TrajectoryRefiner(self.cfg)

    def init_state(self, key: jax.Array, batch: dict, context: dict) -> TrainState:
        _check(batch, context)
        f = batch["features"]
        local = jnp.zeros((f.shape[0], f.shape[1], motion.LOCAL.stop - motion.LOCAL.start), jnp.float32)
        params = jax.jit(lambda k: self.model.init({"params": k}, local))(key)["params"]
        return TrainState.create(params, self.optim.make())

    def _loss(self, params, batch, context, train: bool, key=None):
        feats = jnp.asarray(batch["features"], jnp.float32)
        mask = batch.get("mask")
        rngs = {"dropout": key} if train else None
        pred = self.model.apply({"params": params}, feats[..., motion.LOCAL], train=train, rngs=rngs)
        mean, std = context["norm_mean"], context["norm_std"]
        return trajectory_loss(self.cfg, pred, feats[..., motion.ROOT], mean, std, mask)

    def train_step(self, state: TrainState, batch: dict, key: jax.Array, context: dict):
        """One optimisation step; pure and jittable."""
        _check(batch, context)
        key = jax.random.fold_in(jax.random.fold_in(key, state.step), STREAMS["dropout"])
        loss_fn = lambda p: self._loss(p, batch, context, True, key)  # noqa: E731
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        # optax's Adam bias correction computes float ** int32, which strict dtype promotion (the tests'
        # setting) rejects; the update itself is dtype-clean.
        with jax.numpy_dtype_promotion("standard"):
            new_state = state.apply_gradients(grads)
        metrics = {
            **metrics,
            "grad_norm": optax.tree.norm(grads),
            "lr": jnp.asarray(self.optim.schedule()(state.step), jnp.float32),
        }
        return new_state, metrics

    def eval_step(self, params, batch: dict, context: dict) -> dict:
        """Loss terms without dropout/noise (jittable)."""
        _check(batch, context)
        return self._loss(params, batch, context, False)[1]

    def refine(self, params, features, horizontal_only: bool = False):
        """Normalised features [B, T, 268] with the ROOT slice replaced by the refiner's prediction (only its
        dx, dz with ``horizontal_only``; TrajectoryRefiner.refine)."""
        return self.model.apply({"params": params}, jnp.asarray(features, jnp.float32), horizontal_only,
                                method=TrajectoryRefiner.refine)  # fmt: skip
