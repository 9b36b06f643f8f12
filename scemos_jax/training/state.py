"""The training state shared by every stage (tokenizer, planner, refiner) and the stage contract.

A stage is a small object with pure functions; the generic loop (``scemos_jax.training.loop``) jits its step
once with donation and shardings, checkpoints the whole ``TrainState`` with the data-iterator position, and
resumes exactly. Randomness: the loop passes one base key; the step derives its keys with
``jax.random.fold_in(key, state.step)`` and named streams, so resume needs no extra RNG state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import optax
from flax import struct


class TrainState(struct.PyTreeNode):
    """Everything a run needs to continue: step, parameters, non-parameter model state, optimiser state.

    ``model_state`` holds mutable flax collections other than params (e.g. ``{"vq": {...}}`` with the
    codebook, EMA sums and counts and the initialised flag); it is updated by the step under ``mutable=``
    and checkpointed with the rest. ``ema_params`` is an optional exponential moving average of params
    (None when unused).
    """

    step: jax.Array
    params: Any
    model_state: Any
    opt_state: Any
    ema_params: Any = None
    tx: optax.GradientTransformation = struct.field(pytree_node=False, default=None)

    @classmethod
    def create(cls, params, tx: optax.GradientTransformation, model_state=None, ema: bool = False) -> TrainState:
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            model_state={} if model_state is None else model_state,
            opt_state=tx.init(params),
            ema_params=jax.tree.map(jnp.copy, params) if ema else None,
            tx=tx,
        )

    def apply_gradients(self, grads, model_state=None, ema_decay: float | None = None) -> TrainState:
        # optax mixes weakly typed counters and float32 moments; keep it working under the tests' strict
        # dtype promotion (the model code itself stays strict).
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
        params = optax.apply_updates(self.params, updates)
        ema = self.ema_params
        if ema is not None and ema_decay is not None:
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
        return self.replace(
            step=self.step + 1,
            params=params,
            opt_state=opt_state,
            model_state=self.model_state if model_state is None else model_state,
            ema_params=ema,
        )


class Stage(Protocol):
    """What the generic training loop needs from a stage.

    ``context`` is a pytree of per-dataset device arrays the step reads but never changes (e.g. the scenes'
    height rasters); it is an explicit argument, not a closed-over constant, so it is not baked into the
    compiled program and can be sharded/replicated like any input.
    """

    name: str

    def init_state(self, key: jax.Array, batch: dict, context: Any) -> TrainState: ...

    def train_step(self, state: TrainState, batch: dict, key: jax.Array, context: Any) -> tuple[TrainState, dict]:
        """Pure; returns the new state and scalar metrics (jnp scalars). Must not use Python state."""
        ...


StepFn = Callable[[TrainState, dict, jax.Array, Any], tuple[TrainState, dict]]
