"""Stage 2: training the global motion planner (a :class:`~scemos_jax.training.state.Stage`).

Batches (dicts of arrays, batch axis first; :func:`planner_batch_spec` gives the exact shapes and dtypes)::

    tokens       [B, n]        int32    motion codes of the window from the trained tokenizer, ids in [0, K);
                                        n <= max_tokens (20 for an 80-frame window). A shorter sequence is
                                        followed by PAD (= K + 2) or END (= K + 1); all after it is ignored.
    text_tokens  [B, S, Ct]    float32  cached frozen text-encoder token states (text_input="tokens"),
    text_mask    [B, S]        bool     True on real text tokens (S <= max_text_tokens)
      -- or --
    text_pooled  [B, Ct]       float32  the pooled sentence vector (text_input="pooled")
    image        [B, P, Ci]    float32  cached BEV patch features (P = 49 DINOv2 patches)
    mask         [B]           bool     False on padding rows (they contribute nothing)
    goal         [B, 2]        float32  (only with model.goal_weight > 0) the target's body-frame (x, z) in
    goal_mask    [B]           bool     metres at the window start, and where there is one
                                        (scemos_jax.data.planner_data.window_goals)
    ground_*                            (optional, goal_head="view") grounding examples (PlannerLoader with
                                        ``grounding``): text, ego view and the named object's body-frame goal

Other keys are ignored. The targets are the codes followed by END (:func:`~scemos_jax.models.planner.
teacher_forcing`); the loss is the mean cross-entropy over the codes and END of valid rows, plus ``goal_weight``
times the goal head's Huber loss (in units of GOAL_SCALE_M) over the rows with a goal, plus ``goal_weight``
times the same loss on the grounding examples when the batch has them.
The context is unused (pass None).

RNG: ``key`` is the run's base key; the step folds in ``state.step`` and derives the named streams "dropout",
"cond" (classifier-free-guidance drop masks), "goal" (which rows feed the true goal, ``model.goal_input``) and
"corrupt" (which input codes are replaced, ``model.token_keep_prob``) from it, so a resumed run draws the same numbers.

:class:`~scemos_jax.training.optim.OptimConfig` (``OptimConfig.cosine()``: AdamW, linear warm-up then cosine
decay, global-norm clipping, weight decay on dense kernels only) is the optimiser of every stage.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from scemos_jax.models.planner import (
    GOAL_SCALE_M,
    MotionPlanner,
    PlannerConfig,
    check_text,
    corrupt_tokens,
    planner_loss,
    teacher_forcing,
)
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.state import TrainState

STREAMS = {"dropout": 1, "cond": 2, "goal": 3, "corrupt": 4}  # named RNG streams, folded into the per-step key


def planner_batch_spec(cfg: PlannerConfig, batch_size: int, num_tokens: int | None = None,
                       text_len: int | None = None) -> dict[str, jax.ShapeDtypeStruct]:  # fmt: skip
    """Shapes and dtypes of a planner batch (see the module docstring); ``num_tokens`` defaults to max_tokens,
    ``text_len`` to max_text_tokens."""
    n = cfg.max_tokens if num_tokens is None else int(num_tokens)
    s = cfg.max_text_tokens if text_len is None else int(text_len)
    b = int(batch_size)
    spec = {"tokens": jax.ShapeDtypeStruct((b, n), jnp.int32)}
    if cfg.text_input == "tokens":
        spec["text_tokens"] = jax.ShapeDtypeStruct((b, s, cfg.text_dim), jnp.float32)
        spec["text_mask"] = jax.ShapeDtypeStruct((b, s), jnp.bool_)
    else:
        spec["text_pooled"] = jax.ShapeDtypeStruct((b, cfg.text_dim), jnp.float32)
    spec["image"] = jax.ShapeDtypeStruct((b, cfg.input_patches, cfg.image_dim), jnp.float32)
    spec["mask"] = jax.ShapeDtypeStruct((b,), jnp.bool_)
    if cfg.goal_weight > 0:
        spec["goal"] = jax.ShapeDtypeStruct((b, 2), jnp.float32)
        spec["goal_mask"] = jax.ShapeDtypeStruct((b,), jnp.bool_)
    return spec


def check_planner_batch(cfg: PlannerConfig, batch: dict, where: str = "planner batch") -> None:
    """Raises ValueError naming ``where`` and the key when a batch does not match :func:`planner_batch_spec`."""
    need = ["tokens", "image"] + (["text_tokens", "text_mask"] if cfg.text_input == "tokens" else ["text_pooled"])
    need += ["goal", "goal_mask"] if cfg.goal_weight > 0 else []
    missing = [k for k in need if k not in batch]
    if missing:
        raise ValueError(f"{where}: missing {missing} (text_input={cfg.text_input!r}, goal_weight="
                         f"{cfg.goal_weight}); has {sorted(batch)}")  # fmt: skip
    tok = batch["tokens"]
    if tok.ndim != 2 or not 1 <= tok.shape[1] <= cfg.max_tokens:
        raise ValueError(f"{where}: 'tokens' must be [B, n] with 1 <= n <= {cfg.max_tokens}, got {tuple(tok.shape)}")
    if not jnp.issubdtype(tok.dtype, jnp.integer):
        raise ValueError(f"{where}: 'tokens' must be integer codes, got {tok.dtype}")
    text = batch["text_tokens"] if cfg.text_input == "tokens" else batch["text_pooled"]
    check_text(cfg, text, batch.get("text_mask"), batch["image"], where)
    if text.shape[0] != tok.shape[0]:
        raise ValueError(f"{where}: {tok.shape[0]} token rows but {text.shape[0]} text rows")
    if "mask" in batch and tuple(batch["mask"].shape) != (tok.shape[0],):
        raise ValueError(f"{where}: 'mask' must be [{tok.shape[0]}], got {tuple(batch['mask'].shape)}")


def batch_text(cfg: PlannerConfig, batch: dict):
    """(text, text_mask) of a batch as the planner takes them (text_mask None with pooled text)."""
    if cfg.text_input == "tokens":
        return jnp.asarray(batch["text_tokens"], jnp.float32), jnp.asarray(batch["text_mask"], jnp.bool_)
    return jnp.asarray(batch["text_pooled"], jnp.float32), None


class PlannerStage:
    """Pure functions to train the planner; holds only static settings (safe to close over in jit)."""

    name = "planner"

    def __init__(self, cfg: PlannerConfig, optim: OptimConfig | None = None):
        self.cfg = cfg
        self.optim = OptimConfig.cosine() if optim is None else optim
        self.model = MotionPlanner(cfg)

    def _inputs(self, batch: dict):
        check_planner_batch(self.cfg, batch)
        inputs, targets, weights, _ = teacher_forcing(batch["tokens"], self.cfg)
        mask = batch.get("mask")
        if mask is not None:
            weights = weights * jnp.asarray(mask, jnp.float32)[:, None]
        text, text_mask = batch_text(self.cfg, batch)
        return inputs, targets, weights, text, text_mask, jnp.asarray(batch["image"], jnp.float32)

    @property
    def _with_goal(self) -> bool:
        return self.cfg.goal_weight > 0

    def _grounding_loss(self, params, batch: dict, weights=None):
        """The goal head's Huber loss and error (m) on the batch's grounding examples (``ground_*`` keys): means
        over the rows, or weighted by ``weights`` [B]."""
        text = batch["ground_text_tokens"] if self.cfg.text_input == "tokens" else batch["ground_text_pooled"]
        mask = batch.get("ground_text_mask")
        goal, _ = self.model.apply({"params": params}, jnp.asarray(text, jnp.float32), mask,
                                   jnp.asarray(batch["ground_image"], jnp.float32),
                                   method=MotionPlanner.predict_goal)  # fmt: skip
        goal, true = goal / GOAL_SCALE_M, jnp.asarray(batch["ground_goal"], jnp.float32) / GOAL_SCALE_M
        per = jnp.sum(optax.huber_loss(goal, true, delta=0.25), axis=-1)
        err = jnp.linalg.norm(goal - true, axis=-1) * GOAL_SCALE_M
        w = jnp.ones_like(per) if weights is None else jnp.asarray(weights, jnp.float32)
        n = jnp.maximum(jnp.sum(w), 1.0)
        return jnp.sum(per * w) / n, jnp.sum(err * w) / n

    def _loss(self, out, targets, weights, batch: dict, params=None):
        """Token loss and metrics, plus the weighted goal loss when the model has a goal head (and that of the
        grounding examples when the batch has them and ``params`` are given)."""
        if not self._with_goal:
            return planner_loss(out, targets, weights)
        logits, goal = out
        loss, metrics = planner_loss(logits, targets, weights)
        gm = jnp.asarray(batch["goal_mask"], jnp.float32)
        if "mask" in batch:
            gm = gm * jnp.asarray(batch["mask"], jnp.float32)
        true = jnp.asarray(batch["goal"], jnp.float32) / GOAL_SCALE_M
        per = jnp.sum(optax.huber_loss(goal, true, delta=0.25), axis=-1)  # [B]
        n = jnp.maximum(jnp.sum(gm), 1.0)
        goal_loss = jnp.sum(per * gm) / n
        err = jnp.sum(jnp.linalg.norm(goal - true, axis=-1) * gm) / n * GOAL_SCALE_M
        total = loss + self.cfg.goal_weight * goal_loss
        extra = {}
        if params is not None and "ground_goal" in batch and self.cfg.goal_head == "view":
            g_loss, g_err = self._grounding_loss(params, batch)
            total = total + self.cfg.goal_weight * g_loss
            extra = {"ground_loss": g_loss, "ground_error_m": g_err}
        return total, {**metrics, "token_loss": loss, "loss": total, "goal_loss": goal_loss, "goal_error_m": err,
                       **extra}  # fmt: skip

    def init_state(self, key: jax.Array, batch: dict, context: Any = None) -> TrainState:
        """Fresh parameters and optimiser state; ``batch`` only fixes the shapes."""
        inputs, _, _, text, text_mask, image = self._inputs(batch)
        init = jax.jit(lambda k: self.model.init({"params": k}, inputs, text, text_mask, image,
                                                 return_goal=self._with_goal))  # fmt: skip
        params = init(key)["params"]
        return TrainState.create(params, self.optim.make())

    def train_step(self, state: TrainState, batch: dict, key: jax.Array, context: Any = None):
        """One optimisation step (teacher forcing with dropout and CFG dropping); pure and jittable."""
        inputs, targets, weights, text, text_mask, image = self._inputs(batch)
        key = jax.random.fold_in(key, state.step)
        dropout_key = jax.random.fold_in(key, STREAMS["dropout"])
        cond_key = jax.random.fold_in(key, STREAMS["cond"])
        inputs = corrupt_tokens(inputs, jax.random.fold_in(key, STREAMS["corrupt"]), self.cfg)
        goal, teacher = None, None
        if self.cfg.goal_input:  # rows with a target feed the true goal with probability goal_teacher_prob
            u = jax.random.uniform(jax.random.fold_in(key, STREAMS["goal"]), (inputs.shape[0],))
            goal = jnp.asarray(batch["goal"], jnp.float32)
            teacher = jnp.asarray(batch["goal_mask"], bool) & (u < self.cfg.goal_teacher_prob)

        def loss_fn(params):
            out = self.model.apply(
                {"params": params}, inputs, text, text_mask, image, train=True, cond_key=cond_key,
                rngs={"dropout": dropout_key}, return_goal=self._with_goal, goal=goal, goal_mask=teacher,
            )  # fmt: skip
            return self._loss(out, targets, weights, batch, params)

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

    def eval_step(self, params, batch: dict) -> dict:
        """Teacher-forced loss/accuracy without dropout or CFG dropping (jittable)."""
        inputs, targets, weights, text, text_mask, image = self._inputs(batch)
        out = self.model.apply({"params": params}, inputs, text, text_mask, image, return_goal=self._with_goal)
        return self._loss(out, targets, weights, batch)[1]


def random_planner_batch(cfg: PlannerConfig, batch_size: int, seed: int = 0, text_len: int | None = None) -> dict:
    """A batch of the spec's shapes with random contents (NumPy), for smoke runs and shape checks."""
    rng = np.random.default_rng(seed)
    spec = planner_batch_spec(cfg, batch_size, text_len=text_len)
    out = {}
    for k, s in spec.items():
        if k == "tokens":
            out[k] = rng.integers(0, cfg.codebook_size, s.shape).astype(np.int32)
        elif k in ("mask", "goal_mask"):
            out[k] = np.ones(s.shape, bool)
        elif k == "text_mask":
            lengths = rng.integers(1, s.shape[1] + 1, s.shape[0])
            out[k] = np.arange(s.shape[1])[None] < lengths[:, None]
        else:
            out[k] = rng.standard_normal(s.shape).astype(np.float32)
    return out
