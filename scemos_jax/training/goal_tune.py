"""Training a trained planner's view goal head alone, on many grounding rooms (``scemos tune goal-head``).

A ``goal_head="view"`` planner (scemos_jax/models/planner.py) finds the text's target in the ego view; with
``goal_input`` its goal is what steers the decoder at generation. In training, the decoder takes the *true* goal
wherever a window has a target (``goal_teacher_prob`` 1, the recipe's setting), so the head is the part that turns
the view into the goal a user's plan follows, and in the planner's run it sees one batch of grounding examples per
step. Measured on the 60-room CPU recipe (``results/recipe60-oracle-goal-*``): told the true goal, its planner
reaches 0.68 of the goals from random headings; with its head's goal, 0.26.

This module trains the head's parameters alone (``params["grounding"]``; everything else frozen, so the decoder is
unchanged) with the loss the planner trains it with
(:meth:`~scemos_jax.training.planner_stage.PlannerStage._grounding_loss`), on each step's batch of examples of one
or more ``scemos data grounding`` files plus a batch of the planner's own training windows (those with a target).
The windows matter: trained on grounding examples alone (targets anywhere in the 10 m view), the head forgot that
the targets of real motion windows lie near (1.4 m on the median) and its error on the test windows rose from 0.95
to 1.52 m, while the decoder, which learned with the head's answer for texts without a target, then walked
where it should not (R-precision halved).

Held out: the last ``val_fraction`` of the grounding rooms and the planner's ``data.eval_split`` windows. Every
``eval_every`` steps the head's mean error on both is measured and the parameters with the lowest mean of the two
are kept. The result is saved as the planner's next checkpoint (``latest + 1``), so generation, evaluation and a
resumed planner run pick it up; its meta and ``goal_tune.json`` in the workdir record the files, the settings and
the held-out errors before and after. Running it again on a tuned checkpoint returns that record (idempotent, as
the training stages' resume).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from scemos_jax import fileio
from scemos_jax.config import ConfigError

RESULT_FILE = "goal_tune.json"


@dataclass(frozen=True)
class GoalTuneConfig:
    steps: int = 3000
    batch_size: int = 128
    lr: float = 1e-3  # AdamW, cosine decay to 1 % over the steps
    weight_decay: float = 0.01
    val_fraction: float = 0.1  # of the grounding rooms, held out (the last ones)
    eval_every: int = 250
    seed: int = 0

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1:
            raise ValueError(f"GoalTuneConfig: steps, batch_size and eval_every must be >= 1, got {self}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"GoalTuneConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise ValueError(f"GoalTuneConfig.lr must be > 0, got {self.lr}")


def split_rooms(grounding, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) example indices of a GroundingSet: the held-out ones are those of its last
    ``ceil(val_fraction * rooms)`` rooms (at least one room is kept for each side)."""
    rooms = np.unique(grounding.room)
    if len(rooms) < 2:
        raise ValueError(f"{grounding.path}: needs examples of >= 2 rooms to hold some out, has {len(rooms)}")
    n_val = min(max(int(np.ceil(val_fraction * len(rooms))), 1), len(rooms) - 1)
    val = np.isin(grounding.room, rooms[-n_val:])
    return np.flatnonzero(~val), np.flatnonzero(val)


def head_error_fn(stage):
    """A jitted ``(params, ground_* batch) -> [B]`` distance (m) between the head's goal and the true target."""
    from scemos_jax.models.planner import MotionPlanner

    @jax.jit
    def errors(params, batch):
        text_in = batch.get("ground_text_tokens", batch.get("ground_text_pooled"))
        goal, _ = stage.model.apply({"params": params}, text_in, batch.get("ground_text_mask"),
                                    batch["ground_image"], method=MotionPlanner.predict_goal)  # fmt: skip
        return jnp.linalg.norm(goal - batch["ground_goal"], axis=-1)

    return errors


def _grounding_batches(grounding, text, rows: np.ndarray, text_input: str, batch_size: int = 512):
    """[(ground_* batch, rows it holds)] of examples ``rows``, each batch padded to ``batch_size`` (one shape: one
    compile)."""
    from scemos_jax.data.planner_data import grounding_batch

    out = []
    for i in range(0, len(rows), batch_size):
        idx = rows[i:i + batch_size]
        pad = np.concatenate([idx, np.repeat(idx[-1:], batch_size - len(idx))])
        out.append((grounding_batch(grounding, text, pad, text_input), len(idx)))
    return out


def _batch_errors(params, batches, fn) -> np.ndarray:
    out = [np.asarray(fn(params, b))[:n] for b, n in batches]
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


def head_errors(stage, params, grounding, text, rows: np.ndarray, batch_size: int = 512, *, fn=None) -> np.ndarray:
    """Distance (m) between the head's goal and the true target for examples ``rows`` [N] of a GroundingSet
    (``fn``: a :func:`head_error_fn` of ``stage`` to reuse its compilation)."""
    batches = _grounding_batches(grounding, text, rows, stage.cfg.text_input, batch_size)
    return _batch_errors(params, batches, head_error_fn(stage) if fn is None else fn)


def _summary(errors: np.ndarray) -> dict | None:
    if not len(errors):
        return None
    return {"mean_m": float(errors.mean()), "median_m": float(np.median(errors)),
            "within_0.5m": float(np.mean(errors < 0.5))}  # fmt: skip


def _as_grounding(b: dict) -> dict:
    """A PlannerLoader batch of windows as the ``ground_*`` arrays the goal head's loss takes."""
    out = {"ground_image": b["image"], "ground_goal": b["goal"]}
    if "text_tokens" in b:
        return {**out, "ground_text_tokens": b["text_tokens"], "ground_text_mask": b["text_mask"]}
    return {**out, "ground_text_pooled": b["text_pooled"]}


def _window_errors(params, batches, fn) -> np.ndarray:
    """Distance (m) between the head's goal (``fn``: a :func:`head_error_fn`) and the true one for every window
    with a target of PlannerLoader ``batches``."""
    out = [np.asarray(fn(params, _as_grounding(b)))[b["mask"] & b["goal_mask"]] for b in batches]
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


def tune_goal_head(workdir: str | Path, grounding_paths=None, cfg: GoalTuneConfig | None = None, *,
                   progress: bool = True) -> dict:  # fmt: skip
    """Trains the view goal head of the planner run ``workdir`` (module docstring) and saves it as the next
    checkpoint. ``grounding_paths``: grounding files (a list, or comma-separated); None takes the run's own
    ``data.grounding``. Returns the record written to ``workdir/goal_tune.json``."""
    from scemos_jax.data.format import DatasetError, load_dataset
    from scemos_jax.data.planner_data import PlannerLoader, grounding_batch
    from scemos_jax.features.encoders import make_text_encoder
    from scemos_jax.synth.grounding import load_grounding
    from scemos_jax.training.checkpoint import Checkpointer
    from scemos_jax.training.loop import CHECKPOINT_DIR
    from scemos_jax.training.planner_run import _tokenizer_of, load_planner, planner_caches, split_tokens

    cfg = GoalTuneConfig() if cfg is None else cfg
    workdir = Path(workdir)
    stage, state, config = load_planner(workdir)
    if not stage.cfg.view_goal:
        raise ConfigError(f"{workdir}: the planner has no view goal head (model.goal_head={stage.cfg.goal_head!r}, "
                          f"goal_weight={stage.cfg.goal_weight}); nothing to tune")  # fmt: skip
    ckpt = Checkpointer(workdir / CHECKPOINT_DIR, max_to_keep=int(config.train.keep_checkpoints))
    try:
        meta = ckpt.restore_meta()
        if "goal_tune" in meta:
            if progress:
                print(f"goal head: {workdir} step {meta['step']} is already tuned "
                      f"(held-out error {meta['goal_tune']['after']['score_m']:.2f} m)")  # fmt: skip
            return meta["goal_tune"]
        if grounding_paths is None:
            grounding_paths = (config.get("data") or {}).get("grounding", "")
            if not grounding_paths:
                raise ConfigError(f"{workdir}: the run names no data.grounding; give the grounding files to train on")
        grounding = load_grounding(grounding_paths)
        image = stage.encoder_ids.get("image") or {}
        if (grounding.encoder, grounding.render) != (image.get("encoder"), image.get("render")):
            raise ConfigError(f"{grounding.path}: its views were encoded with {grounding.encoder!r} rendered as "
                              f"{grounding.render!r}, the planner's with {image.get('encoder')!r} as "
                              f"{image.get('render')!r}")  # fmt: skip
        encoder = make_text_encoder(None)
        if encoder.id != stage.encoder_ids.get("text"):
            raise ConfigError(f"{workdir}: its texts were encoded with {stage.encoder_ids.get('text')!r}; the goal "
                              f"head is tuned with the default text encoder {encoder.id!r}")  # fmt: skip
        text = encoder.encode(grounding.texts)
        train_rows, val_rows = split_rooms(grounding, cfg.val_fraction)
        # the planner's own motion windows, a batch of its train.batch_size per step as in its training: its
        # training rooms' (trained on) and its val rooms' (held out)
        ds = load_dataset(config.data.path)
        caches = planner_caches(config, ds)
        tok_dir, _, tok_step = _tokenizer_of(config, workdir)

        def windows(split, train):
            tokens = split_tokens(tok_dir, ds, split, config.data.stride, step=tok_step, progress=progress)
            return PlannerLoader(
                ds, split, int(config.train.batch_size), tokens=tokens, text=caches[0], views=caches[1],
                text_input=stage.cfg.text_input, seed=cfg.seed, length=config.data.window, stride=config.data.stride,
                shuffle=train, drop_remainder=train, repeat=train,
                max_scenes=int((config.get("data") or {}).get("max_scenes", 0)) if train else 0,
            )  # fmt: skip

        train_windows = windows(config.data.split, True)
        try:
            val_windows = list(windows(config.data.eval_split, False))  # one pass, scored at every evaluation
        except DatasetError:  # no windows with a text there: the held-out grounding rooms alone score the head
            val_windows = None

        params = state.params
        opt = optax.adamw(optax.cosine_decay_schedule(cfg.lr, cfg.steps, 0.01), weight_decay=cfg.weight_decay)

        @jax.jit
        def step(head, opt_state, frozen, ground, win, win_weight):
            def loss_fn(h):
                p = {**frozen, "grounding": h}
                # the windows' goal loss as the planner trains it: rows with a target (the others' goal is not
                # supervised, and the decoder learned with the head's answer there)
                return stage._grounding_loss(p, ground)[0] + stage._grounding_loss(p, win, weights=win_weight)[0]

            loss, grads = jax.value_and_grad(loss_fn)(head)
            with jax.numpy_dtype_promotion("standard"):  # optax's bias correction (as TrainState)
                updates, opt_state = opt.update(grads, opt_state, head)
            return optax.apply_updates(head, updates), opt_state, loss

        error_fn = head_error_fn(stage)
        val_ground = _grounding_batches(grounding, text, val_rows, stage.cfg.text_input)  # built once, scored often

        def held_out(head):
            p = {**params, "grounding": head}
            g = _summary(_batch_errors(p, val_ground, error_fn))
            w = _summary(_window_errors(p, val_windows, error_fn)) if val_windows is not None else None
            return {"grounding": g, "windows": w, "score_m": float(np.mean([x["mean_m"] for x in (g, w) if x]))}

        head = params["grounding"]
        opt_state = opt.init(head)
        before = held_out(head)
        best, best_head, best_step, curve = before["score_m"], head, 0, [(0, before)]
        rng = np.random.default_rng([cfg.seed, 11])
        t0 = time.time()
        bar = tqdm(total=cfg.steps, desc="goal head", unit="step", disable=not progress)
        for s in range(1, cfg.steps + 1):
            ground = grounding_batch(grounding, text, train_rows[rng.integers(0, len(train_rows), cfg.batch_size)],
                                     stage.cfg.text_input)  # fmt: skip
            w = next(train_windows)
            weight = (w["mask"] & w["goal_mask"]).astype(np.float32)
            head, opt_state, loss = step(head, opt_state, params, ground, _as_grounding(w), weight)
            if s % cfg.eval_every == 0 or s == cfg.steps:
                m = held_out(head)
                curve.append((s, m))
                if m["score_m"] < best:
                    best, best_head, best_step = m["score_m"], head, s
                bar.set_postfix(loss=f"{float(loss):.4f}", held_out=f"{m['score_m']:.2f} m", best=f"{best:.2f} m")
            bar.update(1)
        bar.close()
        after = held_out(best_head)
        record = {
            "grounding": [str(p) for p in str(grounding.path).split(",")],
            "examples": {"train": len(train_rows), "held_out": len(val_rows)},
            "rooms": {"train": len(np.unique(grounding.room[train_rows])),
                      "held_out": len(np.unique(grounding.room[val_rows]))},
            "windows": {"train": config.data.split, "held_out": config.data.eval_split},
            "config": asdict(cfg),
            "planner_step": int(state.step),
            "best_step": int(best_step),
            "before": before,
            "after": after,
            "curve": [{"step": a, "grounding_m": b["grounding"]["mean_m"],
                       "windows_m": b["windows"]["mean_m"] if b["windows"] else None, "score_m": b["score_m"]}
                      for a, b in curve],
            "seconds": round(time.time() - t0, 1),
        }
        new_step = int(state.step) + 1
        tuned = state.replace(params={**params, "grounding": best_head}, step=jnp.asarray(new_step, jnp.int32))
        ckpt.save(new_step, tuned, {**meta, "step": new_step, "goal_tune": record, "time": time.time()})
        ckpt.wait()
    finally:
        ckpt.close()
    fileio.write_json(workdir / RESULT_FILE, record)
    if progress:
        b, a = before, after
        win = (f", on the {config.data.eval_split} windows {b['windows']['mean_m']:.2f} -> "
               f"{a['windows']['mean_m']:.2f} m" if b["windows"] else "")  # fmt: skip
        print(f"goal head: error on held-out grounding rooms {b['grounding']['mean_m']:.2f} -> "
              f"{a['grounding']['mean_m']:.2f} m{win} (best at step {best_step}); saved as {workdir} step "
              f"{new_step}")  # fmt: skip
    return record
