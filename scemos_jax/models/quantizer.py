"""Vector quantiser with an EMA codebook, dead-code reset and first-batch initialisation (Flax linen).

State (collection ``"vq"``, carried in ``TrainState.model_state`` and checkpointed with it)::

    codebook     [K, D] float32   code vectors
    ema_count    [K]    float32   EMA of the number of batch vectors assigned to each code per training call
    ema_sum      [K, D] float32   EMA of the sum of those vectors (codebook = ema_sum / ema_count)
    initialized  []     bool      False until the first training call has copied batch vectors into the codebook

One training call (``train=True``, applied with ``mutable=["vq"]`` and ``rngs={"vq_reset": key}``):

1. First-batch initialisation: where ``initialized`` is False, the codebook becomes K randomly chosen batch
   vectors (``ema_sum`` = them, ``ema_count`` = 1). Selected with ``jnp.where``, no Python flag, so it is jit-
   and resume-safe.
2. Nearest code by squared Euclidean distance (float32, highest matmul precision so TF32 cannot flip choices).
3. EMA: ``ema_count <- decay ema_count + (1 - decay) n_k``, ``ema_sum <- decay ema_sum + (1 - decay) sum_k``,
   ``codebook <- ema_sum / ema_count`` (codes with ``ema_count <= eps`` keep their vector).
4. Dead-code reset: codes with ``ema_count < reset_threshold`` after the update get a randomly chosen batch
   vector (``ema_sum`` = it, ``ema_count`` = 1). ``reset_threshold`` is in assignments per training call, so it
   scales with the batch: with B windows of n tokens the mean count is B n / K.

The outputs of a training call use the codebook as it was *before* steps 3-4 (after step 1). ``train=False``
never changes the state.

Multi-device: the EMA statistics must be identical on every device. Preferred: run the step under ``jit`` on
the *global* batch with ``jax.sharding`` (auto-partitioning); the sums over the batch are then global and
nothing else is needed (``axis_name=None``). Under ``shard_map``/``pmap``/``vmap`` with a named axis, set
``axis_name``: counts and sums are ``psum``-ed and the candidate vectors for initialisation and reset are
``all_gather``-ed, so every device computes the same state (the caller must pass the same ``vq_reset`` key to
every device).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def nearest_code(z, codebook):
    """Index of the nearest code (squared Euclidean distance) for z [M, D], codebook [K, D] -> [M] int32."""
    dots = jnp.matmul(z, codebook.T, precision=jax.lax.Precision.HIGHEST)  # [M, K]
    dist = jnp.sum(codebook * codebook, axis=-1)[None, :] - 2.0 * dots  # |z|^2 is the same for every code
    return jnp.argmin(dist, axis=-1).astype(jnp.int32)


def _choose_rows(key, pool, weights, k: int):
    """k rows of pool [M, D] chosen at random with probability proportional to weights [M]; without
    replacement when M >= k (distinct vectors), else with replacement."""
    m = pool.shape[0]
    p = weights / jnp.maximum(jnp.sum(weights), 1e-12)
    idx = jax.random.choice(key, m, shape=(k,), replace=m < k, p=p)
    return pool[idx]


class VectorQuantizer(nn.Module):
    """EMA vector quantiser. ``__call__(z [..., D], train, mask) -> (z_q [..., D], aux)``.

    ``z_q`` is the straight-through output ``z + sg[q - z]`` (its gradient is the identity to ``z``).
    ``aux``: ``indices`` [...] int32; ``commitment`` = beta * mean ||sg[q] - z||^2 (mean over elements of the
    valid vectors; the only loss term with a gradient to the encoder from the quantiser); ``perplexity``
    (exp of the entropy of code usage in the batch); ``usage`` (fraction of codes used at least once in the
    batch); ``num_reset`` (codes reset in this call, 0 when ``train=False``). ``mask`` [...] (bool or 0/1)
    excludes padding vectors from the statistics and the loss.
    """

    codebook_size: int
    code_dim: int
    beta: float = 0.1
    decay: float = 0.99
    reset_threshold: float = 1.0
    eps: float = 1e-5
    axis_name: str | None = None

    def setup(self):
        k, d = self.codebook_size, self.code_dim
        self.codebook = self.variable(
            "vq", "codebook", lambda: jax.random.normal(self.make_rng("params"), (k, d), jnp.float32) / (d**0.5)
        )
        self.ema_count = self.variable("vq", "ema_count", lambda: jnp.zeros((k,), jnp.float32))
        self.ema_sum = self.variable("vq", "ema_sum", lambda: jnp.zeros((k, d), jnp.float32))
        self.initialized = self.variable("vq", "initialized", lambda: jnp.zeros((), jnp.bool_))

    def lookup(self, indices):
        """Code vectors [..., D] of indices [...] (int)."""
        return jnp.take(self.codebook.value, jnp.asarray(indices, jnp.int32), axis=0)

    def encode(self, z):
        """Nearest-code indices [...] of z [..., D] (no state change)."""
        flat = z.astype(jnp.float32).reshape(-1, self.code_dim)
        return nearest_code(flat, self.codebook.value).reshape(z.shape[:-1])

    def _sum(self, x):
        return x if self.axis_name is None else jax.lax.psum(x, self.axis_name)

    def _gather(self, x):
        return x if self.axis_name is None else jax.lax.all_gather(x, self.axis_name, tiled=True)

    def __call__(self, z, train: bool = False, mask=None):
        if z.shape[-1] != self.code_dim:
            raise ValueError(f"VectorQuantizer: expected vectors of size {self.code_dim}, got shape {z.shape}")
        k = self.codebook_size
        lead = z.shape[:-1]
        z = z.astype(jnp.float32)
        flat = z.reshape(-1, self.code_dim)  # [M, D]
        w = jnp.ones(flat.shape[:1], jnp.float32) if mask is None else jnp.asarray(mask).reshape(-1).astype(jnp.float32)
        update = train and not self.is_initializing()

        codebook = self.codebook.value
        if update:
            k_init, k_reset = jax.random.split(self.make_rng("vq_reset"))
            pool, pool_w = self._gather(jax.lax.stop_gradient(flat)), self._gather(w)
            init_vecs = _choose_rows(k_init, pool, pool_w, k)
            ready = self.initialized.value
            codebook = jnp.where(ready, codebook, init_vecs)
            ema_count = jnp.where(ready, self.ema_count.value, jnp.ones((k,), jnp.float32))
            ema_sum = jnp.where(ready, self.ema_sum.value, init_vecs)

        idx = nearest_code(jax.lax.stop_gradient(flat), codebook)  # [M]
        q = codebook[idx]  # [M, D]
        onehot = jax.nn.one_hot(idx, k, dtype=jnp.float32) * w[:, None]  # [M, K]
        counts = self._sum(jnp.sum(onehot, axis=0))  # [K]

        num_reset = jnp.zeros((), jnp.int32)
        if update:
            sums = self._sum(jnp.matmul(onehot.T, jax.lax.stop_gradient(flat), precision=jax.lax.Precision.HIGHEST))
            ema_count = self.decay * ema_count + (1.0 - self.decay) * counts
            ema_sum = self.decay * ema_sum + (1.0 - self.decay) * sums
            live = ema_count > self.eps
            new_codebook = jnp.where(live[:, None], ema_sum / jnp.maximum(ema_count, self.eps)[:, None], codebook)
            dead = ema_count < self.reset_threshold
            reset_vecs = _choose_rows(k_reset, pool, pool_w, k)
            self.codebook.value = jnp.where(dead[:, None], reset_vecs, new_codebook)
            self.ema_sum.value = jnp.where(dead[:, None], reset_vecs, ema_sum)
            self.ema_count.value = jnp.where(dead, 1.0, ema_count)
            self.initialized.value = jnp.ones((), jnp.bool_)
            num_reset = jnp.sum(dead.astype(jnp.int32))

        sq = jnp.sum(jnp.square(jax.lax.stop_gradient(q) - flat), axis=-1)  # [M]
        n_valid = jnp.maximum(jnp.sum(w), 1.0)
        commitment = self.beta * jnp.sum(sq * w) / (n_valid * self.code_dim)
        probs = counts / jnp.maximum(jnp.sum(counts), 1.0)
        perplexity = jnp.exp(-jnp.sum(probs * jnp.log(jnp.maximum(probs, 1e-12))))
        usage = jnp.mean((counts > 0).astype(jnp.float32))

        z_q = flat + jax.lax.stop_gradient(q - flat)  # straight-through estimator
        aux = {
            "indices": idx.reshape(lead),
            "commitment": commitment,
            "perplexity": perplexity,
            "usage": usage,
            "num_reset": num_reset,
        }
        return z_q.reshape(*lead, self.code_dim), aux
