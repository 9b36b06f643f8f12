"""Stage 3 wiring: an experiment config and a dataset -> :class:`RefinerStage` and its step context.

``scemos train refiner --config experiments/refiner/<name>.py[:arg] --workdir RUN/refiner [--config.key=value]``
runs :func:`train_refiner_main`: the generic loop (scemos_jax/training/loop.py) over the dataset's
WindowLoader batches with :func:`make_stage`.

Config fields read here (besides :func:`scemos_jax.config.base_config`'s ``train.*`` / ``data.*``)::

    name        a label for tables
    model.*     every field of :class:`~scemos_jax.models.refiner.RefinerConfig` (lambda_r / lambda_v weigh the
                L1 root position (m) and velocity (m/s) terms; fps must be the dataset's)
    optim.*     every field of :class:`~scemos_jax.training.optim.OptimConfig`; ``optim.total_steps``
                0 = ``train.steps`` when the run starts (kept on resume)

``data.path`` "" means the dataset of the sibling tokenizer run (``RUN/tokenizer/config.json`` beside
``RUN/refiner``): the refiner then works in the feature statistics the tokenizer decodes with. The context is
:func:`~scemos_jax.training.refiner_stage.refiner_context` of the dataset's normaliser (the identity with
``data.normalize=False``); the stage's ``encoder_ids`` is ``{"normalizer": digest of those statistics}``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from ml_collections import ConfigDict

from scemos_jax import motion
from scemos_jax.config import ConfigError
from scemos_jax.models.refiner import RefinerConfig
from scemos_jax.training.planner_run import default_tokenizer_workdir, optim_config
from scemos_jax.training.refiner_stage import RefinerStage, refiner_context
from scemos_jax.training.restore import auto_overrides, restore_state, saved_config
from scemos_jax.training.tokenizer_run import _dataclass_from, dataset_normalizer, normalizer_id


def refiner_config(config: ConfigDict, dataset=None) -> RefinerConfig:
    """The :class:`RefinerConfig` of ``config.model``; checks its fps against the dataset's when given."""
    cfg = _dataclass_from(config.get("model"), RefinerConfig, "model")
    if dataset is not None and abs(float(cfg.fps) - float(dataset.fps)) > 1e-9:
        raise ConfigError(
            f"config: model.fps ({cfg.fps}) differs from the dataset's {dataset.fps} fps ({dataset.root})"
        )
    return cfg


def resolve_overrides(config_spec, workdir: str | Path, overrides: Sequence[str] = ()) -> list[str]:
    """The overrides plus ``data.path`` (the sibling tokenizer's dataset) and ``optim.total_steps`` when they
    are left at "" / 0 (module docstring)."""

    def data_path(c):
        tok = default_tokenizer_workdir(workdir)
        try:
            return saved_config(tok, "tokenizer").data.path
        except ConfigError:
            raise ConfigError(
                f"{config_spec}: data.path is empty and there is no tokenizer run at {tok} to take it from; "
                "pass --config.data.path=DIR"
            ) from None

    resolvers = {"data.path": data_path, "optim.total_steps": lambda c: c.train.steps}
    return auto_overrides(config_spec, workdir, overrides, resolvers)


def make_stage(config: ConfigDict, dataset) -> tuple[RefinerStage, dict]:
    """``(RefinerStage, context)`` for ``config`` on ``dataset`` (the ``stage_factory`` of ``train_main``)."""
    norm = dataset_normalizer(config, dataset)
    stage = RefinerStage(refiner_config(config, dataset), optim_config(config))
    stage.encoder_ids = {"normalizer": normalizer_id(norm)}
    return stage, refiner_context(norm)


def train_refiner_main(
    config_spec: str | Path | None,
    workdir: str | Path,
    overrides: Sequence[str] = (),
    *,
    progress: bool = True,
    mesh=None,
) -> int:
    """What ``scemos train refiner`` runs: :func:`~scemos_jax.training.loop.train_main` with :func:`make_stage`.
    ``config_spec`` None resumes from ``workdir/config.json``. Returns the exit status."""
    from scemos_jax.training.loop import train_main

    overrides = resolve_overrides(config_spec, workdir, overrides)
    return train_main(make_stage, config_spec, workdir, overrides, progress=progress, mesh=mesh)


def load_refiner(workdir: str | Path, *, step: int | None = None, dataset=None):
    """The trained refiner of a ``scemos train refiner`` run: ``(stage, state, context, config, dataset)``.

    ``dataset`` defaults to the run's (``config.data.path``); its feature statistics must be the ones the
    refiner was trained with (ConfigError otherwise). ``state`` is checkpoint ``step`` (default: latest).
    """
    from scemos_jax.data.format import load_dataset

    workdir = Path(workdir)
    config = saved_config(workdir, "refiner")
    ds = load_dataset(config.data.path) if dataset is None else dataset
    stage, context = make_stage(config, ds)
    example = {"features": np.zeros((1, 2, motion.FEATURE_DIM), np.float32)}
    state, meta = restore_state(workdir, stage, example, context, step=step)
    if meta.get("encoders") != stage.encoder_ids:
        raise ConfigError(
            f"{workdir}: the refiner was trained with {meta.get('encoders')}, {ds.root} gives {stage.encoder_ids}"
        )
    return stage, state, context, config, ds
