"""A tiny Stage for the training-machinery tests: an MLP regressing the window's start pose from its features.

It exercises everything the loop must carry: params, an Adam state, an EMA of params, a non-param collection
updated in the step (running mean of the inputs and a step counter), per-step noise from
``fold_in(key, step)``, a context pytree, the batch mask, and a NaN injected at a chosen step.
"""

from __future__ import annotations

import contextlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from scemos_jax.training.state import TrainState


class TinyMLP(nn.Module):
    hidden: int = 16

    @nn.compact
    def __call__(self, x, mask, update_stats: bool):  # x [B, D], mask [B]
        mean = self.variable("stats", "mean", jnp.zeros, (x.shape[-1],), jnp.float32)
        count = self.variable("stats", "count", jnp.zeros, (), jnp.int32)
        if update_stats:
            w = mask.astype(jnp.float32)[:, None]  # [B, 1]
            batch_mean = (x * w).sum(0) / jnp.maximum(w.sum(), 1.0)
            mean.value = 0.9 * mean.value + 0.1 * batch_mean
            count.value = count.value + 1
        h = nn.gelu(nn.Dense(self.hidden)(x - mean.value[None, :]))
        return nn.Dense(3)(h)  # [B, 3]


class TinyStage:
    """``name``/``init_state``/``train_step`` as the Stage protocol; ``nan_step`` makes update k NaN."""

    name = "tiny"

    def __init__(self, hidden: int = 16, lr: float = 1e-2, nan_step: int | None = None, noise: float = 0.01):
        self.model = TinyMLP(hidden)
        self.lr, self.nan_step, self.noise = lr, nan_step, noise
        self.tx = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(lr))

    def _inputs(self, batch, key, step):
        x = batch["features"].mean(axis=1)  # [B, 268]
        if key is None:
            return x
        return x + self.noise * jax.random.normal(jax.random.fold_in(key, step), x.shape, x.dtype)

    def init_state(self, key, batch, context) -> TrainState:
        variables = self.model.init(key, self._inputs(batch, None, 0), batch["mask"], update_stats=False)
        return TrainState.create(variables["params"], self.tx, model_state={"stats": variables["stats"]}, ema=True)

    def train_step(self, state: TrainState, batch, key, context):
        x = self._inputs(batch, key, state.step)
        target = batch["start"] * context["scale"][None, :]  # [B, 3]
        w = batch["mask"].astype(jnp.float32)

        def loss_fn(params):
            pred, updated = self.model.apply(
                {"params": params, **state.model_state}, x, batch["mask"], update_stats=True, mutable=["stats"]
            )
            err = ((pred - target) ** 2).sum(-1)  # [B]
            loss = (err * w).sum() / jnp.maximum(w.sum(), 1.0)
            if self.nan_step is not None:
                loss = loss * jnp.where(state.step + 1 == self.nan_step, jnp.nan, 1.0)
            return loss, updated

        (loss, updated), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        # optax's Adam bias correction computes float ** int32, which strict dtype promotion (the tests'
        # setting) rejects; the update itself is dtype-clean.
        with jax.numpy_dtype_promotion("standard"):
            new_state = state.apply_gradients(grads, model_state=dict(updated), ema_decay=0.9)
        return new_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}


def tiny_context():
    return {"scale": jnp.asarray([1.0, 1.0, 0.5], jnp.float32)}


@contextlib.contextmanager
def persistent_compile_cache(path):
    """JAX's persistent compilation cache in ``path`` for the duration (then the previous settings).

    Every Trainer jits a fresh step function, so identical programs compile again in each test; with the
    cache they are loaded instead (seconds per test on a 2-core machine). Results are bitwise the same.
    """
    from jax.experimental.compilation_cache import compilation_cache

    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    before = {n: getattr(jax.config, n) for n in names}
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    compilation_cache.reset_cache()  # the cache is set up once per process, at the first compilation
    try:
        yield
    finally:
        for n, v in before.items():
            jax.config.update(n, v)
        compilation_cache.reset_cache()
