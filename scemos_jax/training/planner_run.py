"""Stage 2 wiring: an experiment config, a trained tokenizer and a prepared dataset -> :class:`PlannerStage`,
its training loader and the token cache.

``scemos train planner --config experiments/planner/<name>.py[:arg] --workdir RUN/planner [--config.key=value]``
runs :func:`train_planner_main`: the generic loop (scemos_jax/training/loop.py) with :func:`make_stage` and a
:class:`~scemos_jax.data.planner_data.PlannerLoader` from :func:`make_loader`.

Config fields read here (besides :func:`scemos_jax.config.base_config`'s ``train.*`` / ``data.*``)::

    name                 a label for tables
    tokenizer_workdir    the ``scemos train tokenizer`` run whose codes the planner predicts;
                         "" = the sibling folder ``tokenizer`` of the planner's workdir (RUN/tokenizer)
    tokenizer_step       its checkpoint step; 0 = the latest when the run starts (kept on resume)
    features.text_encoder / features.image_encoder
                         ids of the cached text / image features to use; "" = the one prepared cache of the
                         dataset (``scemos data prepare``); a run records the ids and refuses others on resume
    features.view        the BEV view of the image features, "corner" or "ego" ("" = the one prepared)
    model.*              the fields of :class:`~scemos_jax.models.planner.PlannerConfig` except the ones the
                         caches and the tokenizer fix: codebook_size and max_tokens (the tokenizer's K and
                         tokens per window), text_dim (text cache), image_dim = view feature dim +
                         POSE_CHANNELS, image_patches (the 7 x 7 grid) and goal_patches (the patches after
                         them: an encoder's fine grid, for the view goal head; view cache)
    optim.*              the fields of :class:`~scemos_jax.training.optim.OptimConfig`;
                         ``optim.total_steps`` 0 = ``train.steps`` when the run starts (kept on resume)

``data.path`` "" means the tokenizer's dataset; ``data.window`` must be the tokenizer's window. Fields left at
"" / 0 are filled in when a run starts and saved in its ``config.json`` (:func:`resolve_overrides`).

Token cache (:func:`split_tokens`): every window of a split, encoded once by the trained tokenizer, is kept in
``<tokenizer_workdir>/tokens/<split>-len<window>-s<stride>-step<step>.npz`` with the dataset path and the
window index it belongs to. The stage's ``encoder_ids`` (saved in every checkpoint; a resume must match) are
``{"text": text encoder id, "image": view cache key (encoder, render, cell), "tokenizer": {step, normalizer,
codebook_size}}``. The resolved PlannerConfig is written to ``<workdir>/model.json`` for :func:`load_planner`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from ml_collections import ConfigDict
from tqdm.auto import tqdm

from scemos_jax import fileio
from scemos_jax.config import ConfigError, flatten
from scemos_jax.data.planner_data import POSE_CHANNELS, PlannerLoader
from scemos_jax.data.windows import WindowLoader, window_index
from scemos_jax.features.cache import CacheError, TextCache, ViewCache, find_text_cache, find_view_cache
from scemos_jax.features.encoders import PATCH_GRID
from scemos_jax.models.planner import PlannerConfig
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.planner_stage import PlannerStage, random_planner_batch
from scemos_jax.training.restore import (
    auto_overrides,
    checkpoint_steps,
    load_tokenizer,
    resolve_step,
    restore_state,
    saved_config,
)
from scemos_jax.training.tokenizer_run import _dataclass_from, dataset_normalizer, normalizer_id, tokenizer_config

TOKENS_DIR = "tokens"
MODEL_FILE = "model.json"
DEFAULT_TOKENIZER_DIR = "tokenizer"
# PlannerConfig fields fixed by the tokenizer and the feature caches, never set in an experiment config
DERIVED_FIELDS = ("codebook_size", "max_tokens", "text_dim", "image_dim", "image_patches", "goal_patches")
ENCODE_BATCH = 128


# --------------------------------------------------------------------------------------------------------------
# Token cache


def token_cache_path(tokenizer_workdir: str | Path, split: str, window: int, stride: int, step: int) -> Path:
    """``<tokenizer_workdir>/tokens/<split>-len<window>-s<stride>-step<step>.npz``."""
    return Path(tokenizer_workdir) / TOKENS_DIR / f"{split}-len{int(window)}-s{int(stride)}-step{int(step)}.npz"


def _read_token_cache(path: Path, ds, windows: np.ndarray) -> np.ndarray | None:
    """The cached codes when ``path`` was made for this dataset and window index, else None."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            same = str(z["dataset"]) == str(Path(ds.root).resolve()) and np.array_equal(z["windows"], windows)
            return np.asarray(z["tokens"], np.int32) if same else None
    except (OSError, KeyError, ValueError):
        return None  # unreadable: encode again and replace it


def encode_windows(stage, state, ds, split: str, *, window: int, stride: int, normalize: bool,
                   batch_size: int = ENCODE_BATCH, progress: bool = False) -> np.ndarray:  # fmt: skip
    """Codes [W, n] int32 of every window of ``window_index(ds, split, window, stride)``, in its order.

    Runs ``stage.encode_tokens`` (jitted once: the last batch is padded to the same shape) over a
    non-shuffled WindowLoader whose features are normalised as the tokenizer's were (``normalize``)."""
    n_windows = len(window_index(ds, split, window, stride))
    n = stage.cfg.num_tokens
    if n_windows == 0:
        return np.zeros((0, n), np.int32)
    bs = min(int(batch_size), n_windows)
    loader = WindowLoader(
        ds, split, bs, length=window, stride=stride, shuffle=False, drop_remainder=False, repeat=False,
        normalize=normalize,
    )  # fmt: skip
    device = jax.local_devices()[0]
    fn = jax.jit(lambda s, f: stage.encode_tokens(s, {"features": f}, None))
    out = []
    for batch in tqdm(loader, total=len(loader), desc=f"tokens {split}", disable=not progress, unit="batch"):
        codes = np.asarray(jax.device_get(fn(state, jax.device_put(batch["features"], device))))
        out.append(codes[batch["mask"]].astype(np.int32))
    return np.concatenate(out).reshape(n_windows, n)


def split_tokens(
    tokenizer_workdir: str | Path,
    ds,
    split: str,
    stride: int,
    *,
    step: int | None = None,
    batch_size: int = ENCODE_BATCH,
    tokenizer: tuple | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Motion codes [W, n] int32 of every window of ``split`` (``window_index(ds, split, window, stride)`` order,
    window = the tokenizer's) from the trained tokenizer in ``tokenizer_workdir``, checkpoint ``step``
    (default: latest).

    Cached in :func:`token_cache_path` together with the dataset path and the window index; a cache made for
    another dataset or window index is encoded again and replaced (atomically). ``tokenizer`` is an already
    loaded :func:`~scemos_jax.training.restore.load_tokenizer` tuple of that step (saves restoring it per split).
    """
    tokenizer_workdir = Path(tokenizer_workdir)
    config = tokenizer[3] if tokenizer is not None else saved_config(tokenizer_workdir, "tokenizer")
    step = resolve_step(tokenizer_workdir, "tokenizer", step)
    window = int(config.data.window)
    windows = window_index(ds, split, window, stride)
    path = token_cache_path(tokenizer_workdir, split, window, stride, step)
    cached = _read_token_cache(path, ds, windows)
    if cached is not None:
        return cached
    if tokenizer is None:
        tokenizer = load_tokenizer(tokenizer_workdir, step=step, dataset=ds)
    stage, state = tokenizer[0], tokenizer[1]
    if int(state.step) != step:
        raise ValueError(f"split_tokens: the tokenizer given is at step {int(state.step)}, not {step}")
    codes = encode_windows(stage, state, ds, split, window=window, stride=stride,
                           normalize=bool(config.data.normalize), batch_size=batch_size, progress=progress)  # fmt: skip
    fileio.write_npz(
        path, tokens=codes, windows=windows, dataset=np.asarray(str(Path(ds.root).resolve())),
        step=np.asarray(step), normalizer=np.asarray(normalizer_id(dataset_normalizer(config, ds))),
    )  # fmt: skip
    return codes


# --------------------------------------------------------------------------------------------------------------
# Config


def default_tokenizer_workdir(workdir: str | Path) -> Path:
    """RUN/tokenizer for a planner workdir RUN/planner."""
    return Path(workdir).parent / DEFAULT_TOKENIZER_DIR


def tokenizer_workdir_of(config: ConfigDict, workdir: str | Path | None) -> Path:
    """The tokenizer run the planner config names (or the default sibling of ``workdir``)."""
    chosen = config.get("tokenizer_workdir", "")
    if chosen:
        return Path(chosen)
    if workdir is None:
        raise ConfigError("config: tokenizer_workdir is empty and no planner workdir is given to default it")
    return default_tokenizer_workdir(workdir)


def resolve_overrides(config_spec, workdir: str | Path, overrides: Sequence[str] = ()) -> list[str]:
    """The overrides plus the fields a planner run fixes when it starts (module docstring): tokenizer_workdir,
    data.path (the tokenizer's dataset), tokenizer_step (its latest checkpoint), optim.total_steps."""

    def tok_dir(c):
        return str(default_tokenizer_workdir(workdir))

    def data_path(c):
        return saved_config(c.tokenizer_workdir, "tokenizer").data.path

    def tok_step(c):
        return resolve_step(c.tokenizer_workdir, "tokenizer")

    resolvers = {"tokenizer_workdir": tok_dir, "data.path": data_path, "tokenizer_step": tok_step,
                 "optim.total_steps": lambda c: c.train.steps}  # fmt: skip
    return auto_overrides(config_spec, workdir, overrides, resolvers)


def planner_config(config: ConfigDict, *, codebook_size: int, max_tokens: int, text_dim: int, image_dim: int,
                   image_patches: int, goal_patches: int = 0) -> PlannerConfig:  # fmt: skip
    """The :class:`PlannerConfig` of ``config.model`` with the fields fixed by the tokenizer and the caches."""
    model = config.get("model")
    if model is None:
        raise ConfigError("config has no 'model' group (experiment configs build it from PlannerConfig)")
    given = sorted(set(model.keys()) & set(DERIVED_FIELDS))
    if given:
        raise ConfigError(
            f"config model: {given} are fixed by the tokenizer and the feature caches; remove them from the config"
        )
    group = ConfigDict(model.to_dict())
    group.update(codebook_size=int(codebook_size), max_tokens=int(max_tokens), text_dim=int(text_dim),
                 image_dim=int(image_dim), image_patches=int(image_patches),
                 goal_patches=int(goal_patches))  # fmt: skip
    return _dataclass_from(group, PlannerConfig, "model")


def view_patches(n: int) -> dict:
    """PlannerConfig's ``image_patches`` and ``goal_patches`` of image features with ``n`` rows per view: the
    7 x 7 grid every image encoder gives, then its fine grid's patches when it has one (``fine_grid``)."""
    grid = PATCH_GRID * PATCH_GRID
    return {"image_patches": min(int(n), grid), "goal_patches": max(int(n) - grid, 0)}


def optim_config(config: ConfigDict) -> OptimConfig:
    """The :class:`OptimConfig` of ``config.optim`` (``total_steps`` 0 = ``train.steps``)."""
    group = ConfigDict(config.optim.to_dict())
    if not group.get("total_steps"):
        group.total_steps = int(config.train.steps)
    return _dataclass_from(group, OptimConfig, "optim")


def planner_caches(config: ConfigDict, ds) -> tuple[TextCache, ViewCache]:
    """The text and view caches of ``ds`` the config selects (``features.*``; "" = the one prepared)."""
    feats = config.get("features") or {}
    text_id, image_id = feats.get("text_encoder", "") or None, feats.get("image_encoder", "") or None
    try:
        # a config without the field predates the ego view: its features are corner views
        view = feats["view"] if "view" in feats else "corner"
        return find_text_cache(ds, text_id), find_view_cache(ds, image_id, view or None)
    except CacheError as e:
        raise CacheError(f"planner features: {e}") from None


def _tokenizer_of(config: ConfigDict, workdir) -> tuple[Path, ConfigDict, int]:
    tok_dir = tokenizer_workdir_of(config, workdir)
    tok_config = saved_config(tok_dir, "tokenizer")
    step = resolve_step(tok_dir, "tokenizer", int(config.get("tokenizer_step", 0)) or None)
    if int(tok_config.data.window) != int(config.data.window):
        raise ConfigError(
            f"config: data.window ({config.data.window}) must be the tokenizer's window "
            f"({tok_config.data.window}, {tok_dir / 'config.json'})"
        )
    return tok_dir, tok_config, step


def make_stage(config: ConfigDict, dataset, *, workdir: str | Path | None = None,
               caches: tuple[TextCache, ViewCache] | None = None) -> tuple[PlannerStage, None]:  # fmt: skip
    """``(PlannerStage, None)`` for ``config`` on ``dataset`` (the ``stage_factory`` of ``train_main``).

    The model's vocabulary and token count come from the tokenizer run, its input sizes from the caches;
    ``stage.encoder_ids`` names the features and the tokenizer (module docstring). With ``workdir`` the
    resolved PlannerConfig is written to ``workdir/model.json``."""
    _, tok_config, step = _tokenizer_of(config, workdir)
    tcfg = tokenizer_config(tok_config)
    text, views = caches if caches is not None else planner_caches(config, dataset)
    cfg = planner_config(
        config, codebook_size=tcfg.codebook_size, max_tokens=tcfg.num_tokens, text_dim=text.feature_dim,
        image_dim=views.feature_dim + POSE_CHANNELS, **view_patches(views.features.shape[1]),
    )  # fmt: skip
    if cfg.text_input == "tokens" and text.tokens.shape[1] > cfg.max_text_tokens:
        raise ConfigError(
            f"config: model.max_text_tokens ({cfg.max_text_tokens}) is below the text cache's "
            f"{text.tokens.shape[1]} tokens per text (encoder {text.encoder_id})"
        )
    if cfg.goal_head == "view" and not views.ego:
        raise ConfigError(
            "config: model.goal_head='view' reads the target's place off the ego view (its patches' floor "
            f"positions), but the view cache {views.key.get('render')} is a corner view; prepare the data with "
            "`scemos data prepare --view ego` and set features.view=ego"
        )
    stage = PlannerStage(cfg, optim_config(config))
    stage.encoder_ids = {
        "text": text.encoder_id,
        "image": dict(views.key),
        "tokenizer": {
            "step": int(step),
            "normalizer": normalizer_id(dataset_normalizer(tok_config, dataset)),
            "codebook_size": int(tcfg.codebook_size),
        },
    }
    if workdir is not None:
        _write_model_record(Path(workdir), {"planner": dataclasses.asdict(cfg), "encoders": stage.encoder_ids})
    return stage, None


def _write_model_record(workdir: Path, record: dict) -> None:
    """Writes ``model.json``. A run with checkpoints keeps its record: it refuses other features or another
    tokenizer (the encoder ids and the derived sizes) here; other config changes are the training loop's to
    refuse (it compares the whole config)."""
    path = workdir / MODEL_FILE
    if path.exists() and checkpoint_steps(workdir):
        record = json.loads(json.dumps(record))  # tuples as lists, as saved

        def fixed(r):
            flat = flatten(r)
            keep = {f"planner.{k}" for k in DERIVED_FIELDS}
            return {k: v for k, v in flat.items() if k.startswith("encoders.") or k in keep}

        old, new = fixed(json.loads(path.read_text())), fixed(record)
        if old != new:
            lines = "\n".join(
                f"  {k}: {old.get(k, '<absent>')!r} (trained) -> {new.get(k, '<absent>')!r} (now)"
                for k in sorted(set(old) | set(new))
                if old.get(k, "<absent>") != new.get(k, "<absent>")
            )
            raise ConfigError(
                f"{path}: this run was trained on other features or another tokenizer than the caches and the "
                f"tokenizer give now:\n{lines}\nUse a new workdir, or the caches and tokenizer it was trained with"
            )
        return
    fileio.write_json(path, record)


def make_loader(
    config: ConfigDict, dataset, *, workdir: str | Path | None = None,
    caches: tuple[TextCache, ViewCache] | None = None, progress: bool = False,
) -> PlannerLoader:  # fmt: skip
    """The training :class:`PlannerLoader` of ``config`` (``data.split``, ``train.batch_size`` / ``seed``),
    encoding the split with the tokenizer first when its token cache is missing."""
    tok_dir, _, step = _tokenizer_of(config, workdir)
    text, views = caches if caches is not None else planner_caches(config, dataset)
    tokens = split_tokens(tok_dir, dataset, config.data.split, config.data.stride, step=step, progress=progress)
    grounding, grounding_text = grounding_examples(config, text)
    return PlannerLoader(
        dataset, config.data.split, config.train.batch_size, tokens=tokens, text=text, views=views,
        text_input=config.model.text_input, seed=config.train.seed, length=config.data.window,
        stride=config.data.stride, shuffle=True, drop_remainder=True, repeat=True, grounding=grounding,
        grounding_text=grounding_text, max_scenes=int((config.get("data") or {}).get("max_scenes", 0)),
    )  # fmt: skip


def grounding_examples(config: ConfigDict, text: TextCache):
    """(GroundingSet, its texts' features) of ``data.grounding`` (a ``scemos data grounding`` file; relative
    paths are taken from the working directory), or (None, None) when the config names none. The texts are
    encoded with the default text encoder, which must be the one of the planner's text cache."""
    path = (config.get("data") or {}).get("grounding", "")
    if not path:
        return None, None
    from scemos_jax.features.encoders import make_text_encoder
    from scemos_jax.synth.grounding import GroundingSet

    if config.model.get("goal_head", "token") != "view" or not config.model.get("goal_weight", 0.0) > 0:
        raise ConfigError("config: data.grounding trains the view goal head; set model.goal_head=view and "
                          "model.goal_weight > 0")  # fmt: skip
    if not Path(path).is_file():
        raise ConfigError(f"config data.grounding: {path}: file not found")
    try:
        examples = GroundingSet(path)
    except ValueError as e:
        raise ConfigError(f"config data.grounding: {e}") from None
    encoder = make_text_encoder(None)
    if encoder.id != text.encoder_id:
        raise ConfigError(
            f"config data.grounding: its texts are encoded with the default text encoder {encoder.id!r}, but the "
            f"planner's text cache is {text.encoder_id!r}"
        )
    return examples, encoder.encode(examples.texts)


def train_planner_main(
    config_spec: str | Path | None,
    workdir: str | Path,
    overrides: Sequence[str] = (),
    *,
    progress: bool = True,
    mesh=None,
) -> int:
    """What ``scemos train planner`` runs: :func:`~scemos_jax.training.loop.train_main` with :func:`make_stage`
    and :func:`make_loader`. ``config_spec`` None resumes from ``workdir/config.json``. Returns the exit status."""
    from scemos_jax.training.loop import train_main

    overrides = resolve_overrides(config_spec, workdir, overrides)
    memo: dict = {}

    def caches(config, ds):
        if "caches" not in memo:
            memo["caches"] = planner_caches(config, ds)
        return memo["caches"]

    def stage_factory(config, ds):
        return make_stage(config, ds, workdir=workdir, caches=caches(config, ds))

    def loader_factory(config, ds):
        return make_loader(config, ds, workdir=workdir, caches=caches(config, ds), progress=progress)

    return train_main(stage_factory, config_spec, workdir, overrides, loader_factory=loader_factory,
                      progress=progress, mesh=mesh)  # fmt: skip


# --------------------------------------------------------------------------------------------------------------
# Restoring


def load_planner(workdir: str | Path, *, step: int | None = None):
    """The trained planner of a ``scemos train planner`` run: ``(stage, state, config)``.

    The PlannerConfig comes from ``workdir/model.json`` (no dataset or cache needed); ``stage.encoder_ids``
    holds the text/image encoder ids and the tokenizer step its inputs and codes must come from.
    ``state`` is checkpoint ``step`` (default: latest) on the first local device.
    """
    workdir = Path(workdir)
    config = saved_config(workdir, "planner")
    path = workdir / MODEL_FILE
    if not path.exists():
        raise ConfigError(f"{path}: not found; is {workdir} the workdir of a `scemos train planner` run?")
    record = json.loads(path.read_text())
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in record["planner"].items()}
    cfg = PlannerConfig(**fields)
    stage = PlannerStage(cfg, optim_config(config))
    stage.encoder_ids = record["encoders"]
    state, meta = restore_state(workdir, stage, random_planner_batch(cfg, 1), None, step=step)
    if meta.get("encoders") != stage.encoder_ids:
        raise ConfigError(
            f"{path}: encoder ids {stage.encoder_ids} differ from the checkpoint's {meta.get('encoders')}"
        )
    return stage, state, config
