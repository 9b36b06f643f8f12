"""The optimiser of every stage: Adam(W) with global-norm clipping, a linear warm-up and an optional cosine decay.

One config class for all stages (the ``optim`` group of every experiment config holds its fields); the stages
differ only in the values:

* the tokenizer (paper Sec. 4.1): the class defaults: Adam, lr 1e-5 (the paper's), b2 0.999, no weight decay,
  a constant learning rate (``total_steps`` 0; an optional linear warm-up first);
* the planner, the refiner and the text-motion evaluator: :meth:`OptimConfig.cosine`: AdamW (weight decay 0.01,
  decoupled), b2 0.99, a linear warm-up from 0 over ``warmup_steps`` then a cosine decay to
  ``lr * final_lr_ratio`` at ``total_steps`` (their run modules replace ``total_steps`` 0 by ``train.steps``
  when a run starts).

Weight decay applies to the dense and convolution kernels only (leaves named "kernel"; not biases, norms,
embeddings, codebooks or learned null vectors); with ``weight_decay`` 0 the optimiser is plain Adam.
"""

from __future__ import annotations

import dataclasses

import flax
import jax.numpy as jnp
import optax

COSINE_DEFAULTS = {"lr": 2e-4, "b2": 0.99, "weight_decay": 0.01, "warmup_steps": 1000, "total_steps": 100_000}


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-5
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 0.0
    clip_norm: float = 1.0  # global-norm clipping of the gradients; 0 disables it
    warmup_steps: int = 0
    total_steps: int = 0  # 0: the learning rate stays at lr after the warm-up; > warmup_steps: cosine decay
    final_lr_ratio: float = 0.01  # the cosine decay ends at lr * final_lr_ratio

    def __post_init__(self):
        bad = []
        if not self.lr > 0:
            bad.append(f"lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0 or self.total_steps < 0:
            bad.append(f"warmup_steps and total_steps must be >= 0, got {self.warmup_steps}, {self.total_steps}")
        if self.total_steps and self.total_steps <= self.warmup_steps:
            bad.append(f"total_steps ({self.total_steps}) must exceed warmup_steps ({self.warmup_steps}), or be 0")
        if self.weight_decay < 0 or self.clip_norm < 0 or not 0 <= self.final_lr_ratio <= 1:
            bad.append("weight_decay and clip_norm must be >= 0 and final_lr_ratio in [0, 1]")
        if bad:
            raise ValueError(f"OptimConfig: {'; '.join(bad)} ({self})")

    @classmethod
    def cosine(cls, **overrides) -> OptimConfig:
        """The planner's, refiner's and evaluator's optimiser (module docstring), with ``overrides``."""
        return cls(**{**COSINE_DEFAULTS, **overrides})

    def schedule(self) -> optax.Schedule | float:
        """The learning rate: a float (constant), or a function of the update count (jittable; float32)."""
        lr, warm, total = self.lr, self.warmup_steps, self.total_steps
        if not total:
            return optax.linear_schedule(0.0, lr, warm) if warm else lr
        final = lr * self.final_lr_ratio

        def fn(count):
            # written out (not optax.warmup_cosine_decay_schedule) to cast the int32 count explicitly: the
            # project runs under jax_numpy_dtype_promotion="strict"
            c = jnp.asarray(count).astype(jnp.float32)
            progress = jnp.clip((c - warm) / (total - warm), 0.0, 1.0)
            decayed = final + (lr - final) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
            return jnp.where(c < warm, lr * c / max(warm, 1), decayed)

        return fn

    def make(self) -> optax.GradientTransformation:
        lr = self.schedule()
        if self.weight_decay:
            opt = optax.adamw(lr, self.b1, self.b2, weight_decay=self.weight_decay, mask=decay_mask)
        else:
            opt = optax.adam(lr, self.b1, self.b2)
        return optax.chain(optax.clip_by_global_norm(self.clip_norm), opt) if self.clip_norm else opt


def decay_mask(params):
    """True on the leaves named "kernel" (dense and conv weights), False elsewhere."""
    flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(params))
    return flax.traverse_util.unflatten_dict({k: k[-1] == "kernel" for k in flat})
