"""Restoring trained stages from their run folders (``scemos train <stage> --workdir DIR``).

Every run folder holds ``config.json`` and ``checkpoints/<step>/`` (scemos_jax/training/loop.py). Restoring
rebuilds the stage from the saved config (the same factory the training run used), builds an abstract state
from it and reads the checkpoint into that layout on one device. The planner runs restore the tokenizer to
encode their training windows; the generation loop restores all three stages.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from scemos_jax import motion
from scemos_jax.config import ConfigError, load_config_json
from scemos_jax.training.checkpoint import Checkpointer, abstract_like
from scemos_jax.training.loop import CHECKPOINT_DIR, CONFIG_FILE


def saved_config(workdir: str | Path, stage_name: str):
    """The locked config of the run in ``workdir``; ConfigError naming the file when there is none. Folder
    paths that do not exist as written are looked up relative to the workdir (loop.relocate_paths)."""
    from scemos_jax.training.loop import relocate_paths

    path = Path(workdir) / CONFIG_FILE
    if not path.exists():
        raise ConfigError(f"{path}: not found; is {workdir} the workdir of a `scemos train {stage_name}` run?")
    config = load_config_json(path)
    relocate_paths(Path(workdir), config)
    return config


def checkpoint_steps(workdir: str | Path) -> list[int]:
    """The complete checkpoint steps of a run folder, oldest first ([] when it has none)."""
    folder = Path(workdir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


def resolve_step(workdir: str | Path, stage_name: str, step: int | None = None) -> int:
    """``step`` checked against the run's checkpoints, or the latest one; ConfigError when missing."""
    steps = checkpoint_steps(workdir)
    if not steps:
        raise ConfigError(
            f"{Path(workdir) / CHECKPOINT_DIR}: no checkpoint; train it first (`scemos train {stage_name} ...`)"
        )
    if step is None:
        return steps[-1]
    if int(step) not in steps:
        raise ConfigError(f"{Path(workdir) / CHECKPOINT_DIR}: no checkpoint at step {step} (steps: {steps})")
    return int(step)


def restore_state(workdir: str | Path, stage, example_batch: dict, context: Any, *, step: int | None = None):
    """(state, meta) of a run's checkpoint ``step`` (default: latest) restored onto the first local device.

    ``example_batch`` only fixes the shapes ``stage.init_state`` builds the abstract state from (any batch size).
    Raises ConfigError when the checkpoint holds another stage.
    """
    step = resolve_step(workdir, stage.name, step)
    abstract = jax.eval_shape(stage.init_state, jax.random.key(0), example_batch, context)
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    ckpt = Checkpointer(Path(workdir) / CHECKPOINT_DIR)
    try:
        meta = ckpt.restore_meta(step)
        if meta.get("stage") != stage.name:
            raise ConfigError(
                f"{Path(workdir) / CHECKPOINT_DIR}: holds a {meta.get('stage')!r} run, not a {stage.name} run"
            )
        state, meta = ckpt.restore(abstract_like(abstract, device), step)
    finally:
        ckpt.close()
    return state, meta


def tokenizer_example_batch(window: int) -> dict:
    """A one-window batch of the tokenizer's input shapes (zeros)."""
    return {
        "features": np.zeros((1, window, motion.FEATURE_DIM), np.float32),
        "start": np.zeros((1, 3), np.float32),
        "scene": np.zeros((1,), np.int32),
        "mask": np.ones((1,), bool),
    }


def load_tokenizer(workdir: str | Path, *, step: int | None = None, dataset=None, progress: bool = False):
    """The trained tokenizer of a ``scemos train tokenizer`` run: ``(stage, state, context, config, dataset)``.

    ``config`` is the run's saved config; ``dataset`` the one given, or the run's own (``config.data.path``).
    The stage and its context (scene rasters, feature statistics) are rebuilt with the tokenizer's stage
    factory on that dataset; ``state`` is checkpoint ``step`` (default: latest) on the first local device.
    Raises ConfigError when the dataset's feature statistics are not the ones the tokenizer was trained with
    (its codes would mean other motions) or its scene cue settings differ.
    """
    from scemos_jax.data.format import load_dataset
    from scemos_jax.training.tokenizer_run import make_stage

    workdir = Path(workdir)
    config = saved_config(workdir, "tokenizer")
    ds = load_dataset(config.data.path) if dataset is None else dataset
    stage, context = make_stage(config, ds, workdir=workdir, progress=progress)
    state, meta = restore_state(workdir, stage, tokenizer_example_batch(stage.cfg.window), context, step=step)
    have, want = meta.get("encoders") or {}, stage.encoder_ids
    scene_settings = lambda ids: {k: v for k, v in (ids.get("scene") or {}).items() if k != "meshes"}  # noqa: E731
    if have.get("normalizer") != want["normalizer"] or scene_settings(have) != scene_settings(want):
        raise ConfigError(
            f"{workdir / CHECKPOINT_DIR}: the tokenizer was trained with {have}, but {ds.root} gives {want} "
            "(other feature statistics or scene cue settings)"
        )
    return stage, state, context, config, ds


# --------------------------------------------------------------------------------------------------------------
# Config fields resolved when a run starts


def _get(config, key: str):
    node = config
    for part in key.split("."):
        node = node[part]
    return node


def _set(config, key: str, value) -> None:
    parts = key.split(".")
    node = config
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value


def _is_auto(value) -> bool:
    return value == "" or (isinstance(value, int) and not isinstance(value, bool) and value == 0)


def auto_overrides(config_spec, workdir: str | Path, overrides, resolvers) -> list[str]:
    """``overrides`` plus ``key=value`` entries for the config fields left at their "auto" value.

    ``resolvers`` maps dotted keys (in order) to ``fn(config) -> value``; a field is auto when it is "" or 0.
    A value is taken from the workdir's saved ``config.json`` when there is one (a resumed run keeps what it
    started with), else from the resolver, which sees the fields resolved before it. Without ``config_spec``
    (resuming from ``config.json``, where everything was resolved at the start) the overrides are returned as
    they are. Values must not contain "=" or start a new override (they are passed as text).
    """
    import json

    from scemos_jax.config import flatten, load_config

    out = list(overrides)
    if config_spec is None:
        return out
    config = load_config(config_spec, overrides)
    saved_path = Path(workdir) / CONFIG_FILE
    saved = flatten(json.loads(saved_path.read_text())) if saved_path.exists() else {}
    for key, resolve in resolvers.items():
        try:
            value = _get(config, key)
        except (KeyError, AttributeError):
            raise ConfigError(f"{config_spec}: missing config field {key}") from None
        if not _is_auto(value):
            continue
        if key in saved and not _is_auto(saved[key]):
            value = saved[key]
        else:
            value = resolve(config)
        _set(config, key, type(_get(config, key))(value))
        out.append(f"{key}={value}")
    return out
