"""The generic training loop that runs any :class:`~scemos_jax.training.state.Stage` (tokenizer, planner, refiner).

What it guarantees:

- ``stage.train_step`` is jitted once (``donate_argnums=0``; state, key and context replicated, batch split
  over the ``"data"`` mesh axis) and compiled once for the whole run, resumed or not.
- Re-running the same command continues exactly where it stopped: the latest orbax checkpoint holds the whole
  ``TrainState`` and the data-iterator position; the step keys come from ``fold_in(key, state.step)``.
- Checkpoints every ``ckpt_every`` steps, at the end, and on SIGINT/SIGTERM (the current step finishes, a
  checkpoint is written, ``train`` returns with ``status="interrupted"``; a second Ctrl-C aborts at once).
- A non-finite metric stops the run with :class:`NonFiniteError` naming the step and the metric; no checkpoint
  is written after it, so the latest one on disk is the last finite state.
- Metrics are accumulated on the device and fetched every ``log_every`` steps (and at checkpoints), the only
  host syncs of the loop; they are averaged over the steps since the last log and written to TensorBoard and
  ``metrics.jsonl`` (scemos_jax.training.metrics_log) with a tqdm bar showing steps/s and the loss.

Workdir layout: ``config.json`` (the run's config, written at start), ``checkpoints/<step>/``, ``logs/``
(``metrics.jsonl`` and TensorBoard event files).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from ml_collections import ConfigDict
from tqdm.auto import tqdm

from scemos_jax import fileio
from scemos_jax.config import (
    ABSENT,
    ConfigError,
    base_config,
    config_diff,
    config_to_dict,
    config_to_json,
    flatten,
    load_config,
    load_config_json,
)
from scemos_jax.training.checkpoint import Checkpointer, abstract_like
from scemos_jax.training.metrics_log import MetricWriter
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.sharding import (
    batch_sharding,
    make_mesh,
    replicate,
    replicated_sharding,
    shard_batch,
    state_shardings,
)
from scemos_jax.training.state import Stage, TrainState

CONFIG_FILE = "config.json"
PATHS_FILE = "paths.json"  # the config's folder paths relative to the workdir: a moved run still finds them
PATH_KEYS = ("data.path", "tokenizer_workdir", "data.grounding")
CHECKPOINT_DIR = "checkpoints"
LOG_DIR = "logs"
# Config keys that may change when a run is resumed: they set how long it runs and how often it logs,
# checkpoints and evaluates, never what it computes.
RESUMABLE_KEYS = ("train.steps", "train.log_every", "train.ckpt_every", "train.eval_every", "train.keep_checkpoints")

EvalFn = Callable[[TrainState], Mapping[str, float]]
Callback = Callable[[int, TrainState], None]


def write_paths(workdir: Path, config) -> None:
    """``PATHS_FILE``: the existing folders the config names (``PATH_KEYS``), relative to ``workdir``, so that
    :func:`relocate_paths` finds them from another working directory or after the run folder (with what it
    refers to) was moved."""
    flat = flatten(config_to_dict(config))
    rel = {}
    for key in PATH_KEYS:
        value = flat.get(key)
        if value and Path(value).exists():
            rel[key] = os.path.relpath(Path(value).resolve(), Path(workdir).resolve())
    fileio.write_json(Path(workdir) / PATHS_FILE, rel)


def relocate_paths(workdir: Path, config) -> None:
    """Rewrites (in place) the config's ``PATH_KEYS`` that do not exist as written (a relative path from
    another working directory, or a moved run) to the ones ``PATHS_FILE`` records relative to ``workdir``."""
    rec = Path(workdir) / PATHS_FILE
    if not rec.exists():
        return
    rel = json.loads(rec.read_text())
    for key, value in rel.items():
        group, _, name = key.rpartition(".")
        node = config[group] if group else config
        if name in node and node[name] and not Path(node[name]).exists() and (Path(workdir) / value).exists():
            node[name] = str((Path(workdir) / value).resolve())


def _same_folder(workdir: Path, key: str, saved, now) -> bool:
    """Whether a ``PATH_KEYS`` value of the saved config and the current one name the same existing folder: the
    saved one as written, or (a relative path from another working directory, a moved run) as ``PATHS_FILE``
    records it relative to ``workdir``."""
    if key not in PATH_KEYS or not isinstance(saved, str) or not isinstance(now, str) or not Path(now).exists():
        return False
    rec = Path(workdir) / PATHS_FILE
    rel = json.loads(rec.read_text()).get(key) if rec.exists() else None
    for place in (Path(saved), None if rel is None else Path(workdir) / rel):
        if place is not None and place.exists() and place.resolve() == Path(now).resolve():
            return True
    return False


class NonFiniteError(FloatingPointError):
    """A metric became NaN or infinite at ``step``; ``metrics`` are the non-finite ones ({name: value}),
    ``last_checkpoint`` the latest (finite) step on disk, or None."""

    def __init__(self, message: str, *, step: int, metrics: dict[str, float], last_checkpoint: int | None):
        super().__init__(message)
        self.step, self.metrics, self.last_checkpoint = step, metrics, last_checkpoint


class ResumeError(ValueError):
    """The workdir holds a run that this call cannot continue (other config, stage or encoders)."""


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns. ``status``: ``"completed"``, ``"interrupted"`` (by ``signal``) or
    ``"already_done"`` (the checkpoint was already at or past ``total_steps``)."""

    state: TrainState
    step: int
    status: str
    signal: str | None = None
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    best: dict | None = None
    num_traces: int = 0


def array_fields(batch: Mapping[str, Any]) -> dict[str, Any]:
    """The array fields of a loader batch (NumPy or jax arrays with a batch axis); other entries are dropped."""
    if not isinstance(batch, Mapping):
        raise TypeError(f"the loader must yield dicts of arrays, got {type(batch).__name__}")
    return {k: v for k, v in batch.items() if isinstance(v, np.ndarray | jax.Array) and np.ndim(v) >= 1}


def _strong(tree):
    """Leaves as strongly typed arrays (under jit): a weak-typed leaf would change type after one step and
    make the jitted step compile twice."""

    def fix(x):
        x = jnp.asarray(x)
        return lax.convert_element_type(x, x.dtype) if _is_numeric(x.dtype) else x

    return jax.tree.map(fix, tree)


def _is_numeric(dtype) -> bool:
    return not jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _check_step_shapes(state, out_state, metrics, name: str) -> list[str]:
    """Metric names of a step after checking it keeps the state's structure, shapes and dtypes."""
    if jax.tree.structure(out_state) != jax.tree.structure(state):
        raise TypeError(
            f"stage {name!r}: train_step returned a state with another tree structure than it was given\n"
            f"  in:  {jax.tree.structure(state)}\n  out: {jax.tree.structure(out_state)}"
        )
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(state), jax.tree.leaves(out_state)):
        if tuple(a.shape) != tuple(b.shape) or a.dtype != b.dtype:
            raise TypeError(
                f"stage {name!r}: train_step changes state{jax.tree_util.keystr(path)} from "
                f"{a.dtype}{list(a.shape)} to {b.dtype}{list(b.shape)}; the state must keep its shapes and dtypes"
            )
    if not isinstance(metrics, Mapping):
        raise TypeError(f"stage {name!r}: train_step must return (state, dict of scalar metrics)")
    for k, v in metrics.items():
        if tuple(v.shape) != () or not jnp.issubdtype(v.dtype, jnp.number):
            raise TypeError(f"stage {name!r}: metric {k!r} is {v.dtype}{list(v.shape)}, expected a numeric scalar")
    return sorted(metrics)


def _zero_acc(names: Sequence[str]) -> dict:
    return {
        "sum": {n: jnp.zeros((), jnp.float32) for n in names},
        "count": jnp.zeros((), jnp.int32),
        "bad_step": jnp.full((), -1, jnp.int32),  # first step with a non-finite metric, -1 if none
        "bad_values": jnp.zeros((len(names),), jnp.float32),  # the metrics of that step, in ``names`` order
    }


def _make_step(stage: Stage, names: Sequence[str], counter: list[int]):
    """The jitted function: stage step + on-device metric accumulation and non-finite detection."""

    def step_fn(state, acc, batch, key, context):
        counter[0] += 1  # Python side effect: runs once per trace, i.e. per compilation
        new_state, metrics = stage.train_step(state, batch, key, context)
        new_state = jax.tree.map(
            lambda n, o: lax.convert_element_type(n, o.dtype) if _is_numeric(o.dtype) else n, new_state, state
        )
        vals = [jnp.asarray(metrics[n]).astype(jnp.float32) for n in names]
        new_acc = dict(acc, count=acc["count"] + 1)
        if vals:
            vec = jnp.stack(vals)  # [M]
            finite = jnp.isfinite(vec)
            first = (acc["bad_step"] < 0) & ~jnp.all(finite)
            new_acc["sum"] = {n: acc["sum"][n] + jnp.where(finite[i], vals[i], 0.0) for i, n in enumerate(names)}
            # state.step counts finished updates, so this update is number state.step + 1
            new_acc["bad_step"] = jnp.where(first, state.step.astype(jnp.int32) + 1, acc["bad_step"])
            new_acc["bad_values"] = jnp.where(first, vec, acc["bad_values"])
        return new_state, new_acc

    return step_fn


class Trainer:
    """Runs ``stage`` for ``total_steps`` steps in ``workdir`` (resuming from its latest checkpoint).

    Args:
      stage: the Stage (``name``, ``init_state(key, batch, context)``, ``train_step(state, batch, key, context)``).
      workdir: run folder; see the module docstring for its layout.
      loader: iterator of dicts of NumPy arrays (the array fields go to the step) with ``state_dict()`` /
        ``load_state_dict()`` for its position (e.g. ``scemos_jax.data.windows.WindowLoader``).
      total_steps: the step the run ends at (``state.step``), counting steps before a resume.
      key: base PRNG key; ``init_state`` and the steps get keys split from it, the same on every resume.
      context: per-dataset pytree the step reads (replicated on the devices once).
      config: the run's config (ConfigDict or mapping); saved as ``config.json`` and compared on resume, where
        only :data:`RESUMABLE_KEYS` may differ.
      log_every, ckpt_every, keep_checkpoints: logging and checkpoint cadence, checkpoints kept on disk.
      eval_fn: ``eval_fn(state) -> {name: float}``, run every ``eval_every`` steps and at the end (at the end
        only when ``eval_every`` is None/0); logged as ``eval/<name>``. It must not keep ``state``: the next
        step donates its buffers.
      best_metric, best_mode: a logged name (e.g. ``"eval/loss"``) whose best value ("min"/"max") and step are
        kept in the checkpoint meta.
      mesh: device mesh (default: every device of every process, :func:`~scemos_jax.training.sharding.make_mesh`);
        a ``("data", "model")`` mesh shards the state FSDP-style
        (:func:`~scemos_jax.training.sharding.state_shardings`).
        With several processes (``jax.distributed``) every process runs the same Trainer; each loads only its
        rows of every batch (the loader's ``set_process_shard``), checkpoints are written collectively, and
        config.json, logs, the progress bar and messages come from process 0 only.
      extra_meta: JSON-able dict saved in every checkpoint meta; its ``"encoders"`` entry (ids of the frozen
        encoders the stage reads features of) must match on resume.
      callbacks: ``cb(step, state)`` after each step (``state`` is donated by the next step: do not keep it).
      handle_signals: catch SIGINT/SIGTERM (only possible in the main thread).
    """

    def __init__(
        self,
        stage: Stage,
        *,
        workdir: str | Path,
        loader: Iterator,
        total_steps: int,
        key: jax.Array,
        context: Any = None,
        config: ConfigDict | Mapping | None = None,
        log_every: int = 50,
        ckpt_every: int = 1000,
        keep_checkpoints: int = 3,
        eval_fn: EvalFn | None = None,
        eval_every: int | None = None,
        best_metric: str | None = None,
        best_mode: str = "min",
        mesh: jax.sharding.Mesh | None = None,
        progress: bool = True,
        extra_meta: Mapping | None = None,
        callbacks: Sequence[Callback] = (),
        handle_signals: bool = True,
    ):
        for label, value in (("total_steps", total_steps), ("log_every", log_every), ("ckpt_every", ckpt_every)):
            if int(value) < 1:
                raise ValueError(f"{label} must be >= 1, got {value}")
        if not (hasattr(loader, "state_dict") and hasattr(loader, "load_state_dict")):
            raise TypeError("the loader needs state_dict()/load_state_dict() so that a resumed run continues exactly")
        if best_mode not in ("min", "max"):
            raise ValueError(f"best_mode must be 'min' or 'max', got {best_mode!r}")
        self.stage, self.loader, self.context, self.config = stage, loader, context, config
        self.workdir = Path(workdir)
        self.total_steps, self.key = int(total_steps), key
        self.log_every, self.ckpt_every, self.keep = int(log_every), int(ckpt_every), int(keep_checkpoints)
        self.eval_fn, self.eval_every = eval_fn, (int(eval_every) if eval_every else None)
        self.best_metric, self.best_mode = best_metric, best_mode
        self.mesh = make_mesh() if mesh is None else mesh
        self.main_process = jax.process_index() == 0
        if jax.process_count() > 1:
            if not hasattr(loader, "set_process_shard"):
                raise TypeError("with several processes the loader needs set_process_shard(index, count)")
            loader.set_process_shard(jax.process_index(), jax.process_count())
        self.progress, self.extra_meta = progress, dict(extra_meta or {})
        self.callbacks, self.handle_signals = tuple(callbacks), handle_signals
        self._traces = [0]
        self._jitted = None
        self._signal: int | None = None
        self.best: dict | None = None
        self.last_metrics: dict[str, float] = {}

    # ---------------------------------------------------------------------------------------------------------
    @property
    def num_traces(self) -> int:
        """How many times the step was traced (= compiled) in this Trainer."""
        return self._traces[0]

    def _on_signal(self, signum, frame) -> None:
        if self._signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop without waiting for the step
        self._signal = signum

    def _install_signals(self) -> dict:
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return {}
        previous = {}
        for s in (signal.SIGINT, signal.SIGTERM):
            previous[s] = signal.getsignal(s)
            signal.signal(s, self._on_signal)
        return previous

    def _check_resume(self, ckpt: Checkpointer, latest: int | None) -> dict | None:
        """Meta of the checkpoint to resume from (after checking config, stage and encoders), and config.json."""
        meta = ckpt.restore_meta(latest) if latest is not None else None
        cfg_path = self.workdir / CONFIG_FILE
        if meta is not None:
            if meta.get("stage") != self.stage.name:
                raise ResumeError(
                    f"{ckpt.directory}: holds a {meta.get('stage')!r} run, not {self.stage.name!r}; use another workdir"
                )
            want, have = self.extra_meta.get("encoders"), meta.get("encoders")
            if want != have:
                raise ResumeError(
                    f"{ckpt.directory}: the run was trained on features of encoders {have}, this run uses {want}"
                )
            if self.config is not None:
                if cfg_path.exists():
                    saved, source = json.loads(cfg_path.read_text()), str(cfg_path)
                else:
                    saved, source = meta.get("config") or {}, f"{ckpt.directory} (step {latest} meta)"
                diff = config_diff(saved, self.config, ignore=RESUMABLE_KEYS)
                diff = {k: v for k, v in diff.items() if not _implicit(k, *v) and not _same_folder(self.workdir, k, *v)}
                if diff:
                    lines = "\n".join(
                        f"  {k}: {a!r} (saved) -> {b!r} (now)" for k, a, b in ((k, *v) for k, v in diff.items())
                    )
                    raise ResumeError(
                        f"{source}: the config differs from the one this run was started with in "
                        f"{', '.join(diff)}:\n{lines}\nUse a new workdir, or resume with the saved config "
                        f"(only {', '.join(RESUMABLE_KEYS)} may change)"
                    )
        if self.config is not None and self.main_process:
            fileio.write_bytes(cfg_path, config_to_json(self.config).encode())
            write_paths(self.workdir, self.config)
        return meta

    def _meta(self, step: int) -> dict:
        return {
            "step": step,
            "stage": self.stage.name,
            "data": self.loader.state_dict(),
            "config": config_to_dict(self.config) if self.config is not None else None,
            "metrics": dict(self.last_metrics),
            "best": self.best,
            "time": time.time(),
            **self.extra_meta,
        }

    def _update_best(self, step: int, metrics: Mapping[str, float]) -> None:
        if self.best_metric is None or self.best_metric not in metrics:
            return
        v = float(metrics[self.best_metric])
        better = self.best is None or (v < self.best["value"] if self.best_mode == "min" else v > self.best["value"])
        if better and np.isfinite(v):
            self.best = {"metric": self.best_metric, "mode": self.best_mode, "value": v, "step": step}

    # ---------------------------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._signal = None
        mesh = self.mesh
        rep, data = replicated_sharding(mesh), batch_sharding(mesh)
        multi = jax.process_count() > 1
        previous_handlers = self._install_signals()
        ckpt = Checkpointer(self.workdir / CHECKPOINT_DIR, max_to_keep=self.keep)
        writer = None
        bar = None
        try:
            latest = ckpt.latest_step()
            meta = self._check_resume(ckpt, latest)
            if meta is not None:
                self.loader.load_state_dict(meta["data"])
                self.best = meta.get("best")
                self.last_metrics = dict(meta.get("metrics") or {})

            init_key, step_key = jax.random.split(self.key)
            step_key = replicate(step_key, mesh)
            context = replicate(self.context, mesh)
            # The first batch serves both to build the state and as the first training batch, so the data
            # position is the same whether the state comes from init or from a checkpoint.
            batch = shard_batch(array_fields(next(self.loader)), mesh)

            def init_fn(k, b, c):
                return _strong(self.stage.init_state(k, b, c))

            abstract = jax.eval_shape(init_fn, init_key, batch, context)
            state_sh = state_shardings(abstract, mesh)  # replicated, or FSDP-split on a ("data", "model") mesh
            if latest is None:
                # jitted: op-by-op flax init compiles every primitive separately (seconds on CPU)
                state = jax.jit(init_fn, out_shardings=state_sh)(init_key, batch, context)
            else:
                state, _ = ckpt.restore(abstract_like(abstract, state_sh), latest)
                if int(state.step) != latest:
                    raise ResumeError(f"{ckpt.directory}: step {latest} holds state.step = {int(state.step)}")
            step = int(state.step)

            out_state, out_metrics = jax.eval_shape(self.stage.train_step, state, batch, step_key, context)
            names = _check_step_shapes(state, out_state, out_metrics, self.stage.name)
            zero_acc = replicate(_zero_acc(names), mesh)
            self._jitted = jax.jit(
                _make_step(self.stage, names, self._traces),
                donate_argnums=0,
                in_shardings=(state_sh, rep, data, rep, rep),
                out_shardings=(state_sh, rep),
            )

            if step >= self.total_steps:
                if self.main_process:
                    print(f"{self.stage.name}: {self.workdir} is already at step {step} (total {self.total_steps})")
                return TrainResult(state, step, "already_done", None, self.last_metrics, self.best, self.num_traces)

            writer = MetricWriter(self.workdir / LOG_DIR, resume_step=step) if self.main_process else None
            bar = tqdm(
                total=self.total_steps, initial=step, unit="step", desc=self.stage.name,
                disable=not (self.progress and self.main_process), dynamic_ncols=True, mininterval=1.0,
            )  # fmt: skip
            acc = zero_acc
            last_saved = latest
            t_log, step_log = time.perf_counter(), step
            status = "completed"
            while step < self.total_steps:
                if batch is None:
                    try:
                        batch = shard_batch(array_fields(next(self.loader)), mesh)
                    except StopIteration:
                        raise RuntimeError(
                            f"the loader ran out of batches at step {step} of {self.total_steps}; "
                            "training loaders must repeat"
                        ) from None
                state, acc = self._jitted(state, acc, batch, step_key, context)
                batch = None
                step += 1
                bar.update(1)
                for cb in self.callbacks:
                    cb(step, state)
                last = step == self.total_steps
                boundary = step % self.log_every == 0 or step % self.ckpt_every == 0 or last
                # Several processes stop together: a signal is acted on at the next log/checkpoint boundary, where
                # the processes agree on it (one allgather), so that none waits in a collective the others left.
                stop = self._signal is not None if not multi else boundary and _any_process(self._signal is not None)
                do_log = step % self.log_every == 0 or last or stop
                do_ckpt = step % self.ckpt_every == 0 or last or stop
                do_eval = (
                    self.eval_fn is not None
                    and not stop
                    and ((self.eval_every is not None and step % self.eval_every == 0) or last)
                )
                if not (do_log or do_ckpt or do_eval):
                    continue

                host = jax.device_get(acc)  # the loop's host sync
                if host["bad_step"] >= 0:
                    ckpt.wait()
                    good = ckpt.latest_step()
                    bad = {n: float(v) for n, v in zip(names, host["bad_values"]) if not np.isfinite(v)}
                    where = f"step {good} in {ckpt.directory}" if good is not None else "none (no checkpoint yet)"
                    listed = ", ".join(f"{n} = {v}" for n, v in bad.items())
                    raise NonFiniteError(
                        f"{self.stage.name}: non-finite metric at step {int(host['bad_step'])} ({listed}); "
                        f"stopped without saving. Last good checkpoint: {where}",
                        step=int(host["bad_step"]), metrics=bad, last_checkpoint=good,
                    )  # fmt: skip
                logged = {}
                if do_log and int(host["count"]) > 0:
                    now = time.perf_counter()
                    count = int(host["count"])
                    logged = {f"train/{n}": float(host["sum"][n]) / count for n in names}
                    logged["perf/steps_per_sec"] = (step - step_log) / max(now - t_log, 1e-9)
                    t_log, step_log = now, step
                    acc = zero_acc
                    shown = "loss" if "loss" in names else (names[0] if names else None)
                    if shown is not None:
                        bar.set_postfix({shown: f"{logged[f'train/{shown}']:.4g}"}, refresh=False)
                if do_eval:
                    logged.update({k if "/" in k else f"eval/{k}": float(v) for k, v in self.eval_fn(state).items()})
                if logged:
                    if writer is not None:
                        writer.write(step, logged)
                    self.last_metrics.update(logged)
                    self._update_best(step, logged)
                if do_ckpt and step != last_saved:
                    ckpt.save(step, state, self._meta(step))
                    last_saved = step
                if stop:
                    status = "interrupted"
                    break
            ckpt.wait()
            sig = signal.Signals(self._signal).name if self._signal is not None else None
            return TrainResult(state, step, status, sig, dict(self.last_metrics), self.best, self.num_traces)
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
            ckpt.close()
            for s, h in previous_handlers.items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)


# Fields a config saved by an earlier version may lack, with the value they had implicitly: the shared optimiser's
# defaults (the tokenizer's config had no total_steps / final_lr_ratio before the stages shared OptimConfig).
IMPLICIT_DEFAULTS = {f"optim.{f.name}": f.default for f in dataclasses.fields(OptimConfig)}


def _implicit(key: str, saved, now) -> bool:
    """A key the saved config lacks and the current one sets to the value it had implicitly: no difference."""
    return saved == ABSENT and key in IMPLICIT_DEFAULTS and now == IMPLICIT_DEFAULTS[key]


def _any_process(flag: bool) -> bool:
    """True when ``flag`` is true on any process (a collective: every process must call it)."""
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag], np.int32))))


def train(stage: Stage, **kwargs) -> TrainResult:
    """Runs (or resumes) a stage's training; keyword arguments as :class:`Trainer`. Returns a TrainResult."""
    return Trainer(stage, **kwargs).run()


# --------------------------------------------------------------------------------------------------------------
StageFactory = Callable[[ConfigDict, Any], tuple[Stage, Any]]
EvalFactory = Callable[[ConfigDict, Any, Stage, Any], EvalFn]
LoaderFactory = Callable[[ConfigDict, Any], Iterator]


def _require(config: ConfigDict, keys: Sequence[str], source: str) -> None:
    for key in keys:
        node = config
        for part in key.split("."):
            if not isinstance(node, ConfigDict) or part not in node:
                raise ConfigError(f"{source}: missing config field {key} (experiment configs extend base_config())")
            node = node[part]


def train_main(
    stage_factory: StageFactory,
    config_path: str | Path | None,
    workdir: str | Path,
    overrides: Sequence[str] = (),
    *,
    eval_factory: EvalFactory | None = None,
    loader_factory: LoaderFactory | None = None,
    progress: bool = True,
    mesh: jax.sharding.Mesh | None = None,
) -> int:
    """What ``scemos train <stage> --config FILE[:arg] --workdir DIR [--config.key=value ...]`` runs.

    Loads the config (``FILE[:arg]``, or ``DIR/config.json`` when resuming without ``--config``), applies the
    overrides, opens ``config.data.path``, builds the training WindowLoader from ``config.data`` /
    ``config.train`` (or calls ``loader_factory(config, dataset)`` for another loader with the same
    ``state_dict``/``load_state_dict`` contract, e.g. the planner's), calls ``stage_factory(config, dataset) ->
    (stage, context)`` (and ``eval_factory(config, dataset, stage, context) -> eval_fn`` when given) and trains
    for ``config.train.steps`` steps. A stage attribute ``encoder_ids`` (JSON-able) is stored in the checkpoints
    and must match on resume.

    Returns the exit status: 0 when done, 128 + signal number when interrupted (checkpoint saved; run the same
    command to continue), 3 on a non-finite metric (message on stderr).
    """
    from scemos_jax.data.format import load_dataset
    from scemos_jax.data.windows import WindowLoader

    workdir = Path(workdir)
    if config_path is not None:
        config, source = load_config(config_path, overrides), str(config_path)
    else:
        saved = workdir / CONFIG_FILE
        if not saved.exists():
            raise ConfigError(f"{saved}: not found; start a run with --config FILE (resuming needs the saved config)")
        config, source = load_config_json(saved, overrides), str(saved)
    _require(config, list(flatten(config_to_dict(base_config()))), source)
    if not config.data.path:
        raise ConfigError(f"{source}: data.path is empty; set it in the config or pass --config.data.path=DIR")
    ds = load_dataset(config.data.path)
    if loader_factory is not None:
        loader = loader_factory(config, ds)
    else:
        loader = WindowLoader(
            ds, config.data.split, config.train.batch_size, seed=config.train.seed, length=config.data.window,
            stride=config.data.stride, shuffle=True, drop_remainder=True, repeat=True,
            normalize=config.data.normalize,
        )  # fmt: skip
    stage, context = stage_factory(config, ds)
    eval_fn = eval_factory(config, ds, stage, context) if eval_factory is not None else None
    encoders = getattr(stage, "encoder_ids", None)
    try:
        result = train(
            stage, workdir=workdir, loader=loader, context=context, config=config,
            total_steps=config.train.steps, key=jax.random.key(config.train.seed),
            log_every=config.train.log_every, ckpt_every=config.train.ckpt_every,
            keep_checkpoints=config.train.keep_checkpoints, eval_fn=eval_fn,
            eval_every=config.train.eval_every or None, best_metric=config.train.best_metric or None,
            best_mode=config.train.best_mode,
            mesh=mesh, progress=progress, extra_meta={"encoders": encoders},
        )  # fmt: skip
    except NonFiniteError as e:
        print(f"scemos train: {e}", file=sys.stderr)
        return 3
    if result.status == "interrupted" and jax.process_index() == 0:
        print(
            f"{stage.name}: interrupted by {result.signal} at step {result.step}; checkpoint saved in "
            f"{workdir / CHECKPOINT_DIR}. Run the same command to continue.",
            file=sys.stderr,
        )
    if result.status == "interrupted":  # another process's signal stops this one too: report it as SIGTERM
        return 128 + int(signal.Signals[result.signal or "SIGTERM"])
    return 0
