"""Stage 1 wiring: an experiment config and a dataset -> :class:`TokenizerStage` and its step context.

This is the ``stage_factory`` that :func:`scemos_jax.training.loop.train_main` calls for
``scemos train tokenizer --config experiments/tokenizer/<name>.py[:arg] --workdir DIR [--config.key=value ...]``.

Config fields read here (besides :func:`scemos_jax.config.base_config`'s ``train.*`` / ``data.*``)::

    name            the paper row ("ours", "A1", ...); only a label for tables
    model.*         every field of :class:`~scemos_jax.models.tokenizer.TokenizerConfig` (window in frames, extents
                    and heights in metres); ``model.window`` must equal ``data.window``
    optim.*         every field of :class:`~scemos_jax.training.optim.OptimConfig`
    scene.raster_cell     height-raster cell (metres) of the scenes the heightmaps are sampled from
    scene.occupancy_cell  voxel edge (metres) of the occupancy grids (A3, ``model.scene="voxel"``)
    scene.cache_dir       cache folder of the rasters (``rasters/``, shared with ``scemos data prepare``) and
                          occupancy grids (``occupancy/``); "" = ``<dataset>/cache`` when the dataset folder is
                          writable, else ``<workdir>/cache``
    eval.*          what :mod:`scemos_jax.evaluation.tokenizer_eval` reads (batch size, split, tolerances)

The context holds the dataset's :class:`~scemos_jax.scene.raster.RasterStack` (heightmap variants) or
:class:`~scemos_jax.scene.occupancy.OccupancyStack` (voxel variant) and the feature statistics; heightmaps and
occupancy are sampled on the device inside the jitted step. The stage's ``encoder_ids`` (kept in every
checkpoint; a resume must match them) name what the features and cues were computed with: the normaliser's
digest and the scene representation with the digests of the scene meshes.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from ml_collections import ConfigDict

from scemos_jax import motion
from scemos_jax.config import ConfigError
from scemos_jax.models.tokenizer import TokenizerConfig
from scemos_jax.scene.occupancy import OccupancyStack, dataset_occupancy
from scemos_jax.scene.raster import RasterStack, dataset_rasters
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.tokenizer_stage import TokenizerStage

CACHE_DIR_NAME = "cache"


def _dataclass_from(group: ConfigDict | None, cls, where: str):
    """``cls(**group)`` with errors naming the config group and the bad fields."""
    if group is None:
        raise ConfigError(f"config has no {where!r} group (experiment configs build it from {cls.__name__})")
    values = group.to_dict() if isinstance(group, ConfigDict) else dict(group)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"config {where}: unknown fields {unknown} (fields of {cls.__name__}: {sorted(known)})")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config {where}: {e}") from None


def tokenizer_config(config: ConfigDict) -> TokenizerConfig:
    """The :class:`TokenizerConfig` of ``config.model``; checks it against ``config.data.window``. A model group
    without ``scene_stem`` was saved before the patch stem existed: its scene encoder is the "conv" one."""
    model = config.get("model")
    if model is not None and "scene_stem" not in model:
        model = ConfigDict({**model.to_dict(), "scene_stem": "conv"})
    cfg = _dataclass_from(model, TokenizerConfig, "model")
    if cfg.window != config.data.window:
        raise ConfigError(
            f"config: model.window ({cfg.window}) and data.window ({config.data.window}) must be equal "
            "(the tokenizer's window is the loader's)"
        )
    return cfg


def optim_config(config: ConfigDict) -> OptimConfig:
    """The :class:`OptimConfig` of ``config.optim``."""
    return _dataclass_from(config.get("optim"), OptimConfig, "optim")


def normalizer_id(norm: motion.Normalizer) -> str:
    """``"sha256:<16 hex>"`` of the normaliser's float32 mean and std: what the features were scaled with."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(norm.mean, np.float32).tobytes())
    h.update(np.ascontiguousarray(norm.std, np.float32).tobytes())
    return "sha256:" + h.hexdigest()[:16]


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK)


def cache_dir(config: ConfigDict, dataset, workdir: str | Path | None = None) -> Path | None:
    """Folder for the cached scene rasters / occupancy grids (see the module docstring); None: no cache."""
    scene = config.get("scene")
    chosen = scene.get("cache_dir", "") if scene is not None else ""
    if chosen:
        return Path(chosen)
    inside = Path(dataset.root) / CACHE_DIR_NAME
    if _writable(inside):
        return inside
    if workdir is not None:
        return Path(workdir) / CACHE_DIR_NAME
    return None


def _scene_cell(config: ConfigDict, key: str, default: float) -> float:
    scene = config.get("scene")
    return float(scene.get(key, default)) if scene is not None else default


def identity_normalizer() -> motion.Normalizer:
    """Mean 0, std 1: the statistics of features that are not normalised (``data.normalize=False``)."""
    return motion.Normalizer(np.zeros(motion.FEATURE_DIM, np.float32), np.ones(motion.FEATURE_DIM, np.float32))


def scene_stacks(
    cfg: TokenizerConfig, config: ConfigDict, dataset, *, cache: Path | None, progress: bool = False
) -> tuple[RasterStack | None, OccupancyStack | None, dict]:
    """(RasterStack or None, OccupancyStack or None, scene id record) that ``cfg.scene`` needs."""
    if cfg.scene == "heightmap":
        cell = _scene_cell(config, "raster_cell", 0.02)
        rasters = dataset_rasters(dataset, cell, cache_dir=_sub(cache, "rasters"), progress=progress)
        digest = _digest_of(r.source for r in rasters)
        ids = {"kind": "heightmap", "cell": cell, "meshes": digest}
        return RasterStack.from_rasters(rasters, dataset.scene_ids), None, ids
    if cfg.scene == "voxel":
        cell = _scene_cell(config, "occupancy_cell", 0.05)
        grids = dataset_occupancy(dataset, cell, cache_dir=_sub(cache, "occupancy"), progress=progress)
        digest = _digest_of(g.source for g in grids)
        ids = {"kind": "voxel", "cell": cell, "meshes": digest}
        return None, OccupancyStack.from_grids(grids, dataset.scene_ids), ids
    return None, None, {"kind": "none"}


def _sub(cache: Path | None, name: str) -> Path | None:
    return None if cache is None else Path(cache) / name


def scene_rasters(config: ConfigDict, dataset, *, workdir=None, progress: bool = False) -> list:
    """Host-side height rasters of every scene (``scene.raster_cell``; cached like the stage's), in
    ``dataset.scene_ids`` order: the surfaces the evaluation scores contact and penetration against."""
    cell = _scene_cell(config, "raster_cell", 0.02)
    cache = _sub(cache_dir(config, dataset, workdir), "rasters")
    return dataset_rasters(dataset, cell, cache_dir=cache, progress=progress)


def _digest_of(sources) -> str:
    h = hashlib.sha256()
    for s in sources:
        h.update(str(s).encode())
        h.update(b"\0")
    return "sha256:" + h.hexdigest()[:16]


def dataset_normalizer(config: ConfigDict, dataset) -> motion.Normalizer:
    """The statistics the loader's features are scaled with (the dataset's, or the identity)."""
    return dataset.normalizer if config.data.normalize else identity_normalizer()


def make_stage(
    config: ConfigDict, dataset, *, workdir: str | Path | None = None, progress: bool = True
) -> tuple[TokenizerStage, dict]:
    """``(TokenizerStage, context)`` for ``config`` on ``dataset`` (the ``stage_factory`` of ``train_main``).

    The context is ``{"rasters", "occupancy", "norm_mean", "norm_std"}`` (TokenizerStage.make_context); the
    stage's ``encoder_ids`` is ``{"normalizer": digest, "scene": {kind, cell, meshes digest}}``.
    """
    cfg = tokenizer_config(config)
    optim = optim_config(config)
    norm = dataset_normalizer(config, dataset)
    stage = TokenizerStage(cfg, norm, optim)
    rasters, occupancy, scene_id = scene_stacks(
        cfg, config, dataset, cache=cache_dir(config, dataset, workdir), progress=progress
    )
    context = stage.make_context(rasters=rasters, occupancy=occupancy)
    stage.encoder_ids = {"normalizer": normalizer_id(norm), "scene": scene_id}
    return stage, context


def train_tokenizer_main(
    config_spec: str | Path | None,
    workdir: str | Path,
    overrides: Sequence[str] = (),
    *,
    progress: bool = True,
    mesh=None,
) -> int:
    """What ``scemos train tokenizer`` runs: :func:`~scemos_jax.training.loop.train_main` with
    :func:`make_stage`. ``config_spec`` None resumes from ``workdir/config.json``. Returns the exit status."""
    from scemos_jax.training.loop import train_main

    factory = functools.partial(make_stage, workdir=workdir, progress=progress)
    return train_main(factory, config_spec, workdir, overrides, progress=progress, mesh=mesh)
