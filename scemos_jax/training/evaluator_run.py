"""The text-motion evaluator's wiring: config + dataset -> :class:`EvaluatorStage`, training, restoring, and its
own report on ground-truth data.

``scemos train evaluator --config experiments/evaluator/default.py[:cpu|:tiny] --workdir DIR
--config.data.path=DATASET`` trains it on the train split's annotated segments (the generic loop,
scemos_jax/training/loop.py: checkpoints, exact resume, logs). ``scemos eval evaluator --workdir DIR [--split
test]`` embeds every annotated segment of the split and its text and writes ``DIR/eval_<split>.json``:
R-precision top-1/2/3 of the real motions against their texts (pools of 32, repeated), MM-Dist, diversity,
and FID between two random halves of the split (the sampling floor of FID at this set size). That R-precision
is the ceiling every generated row is read against.

Config fields (besides :func:`scemos_jax.config.base_config`'s)::

    name                    a label
    model.*                 :class:`~scemos_jax.models.evaluator.EvaluatorConfig` (``max_frames``: crop length)
    optim.*                 :class:`~scemos_jax.training.optim.OptimConfig` (total_steps 0 = train.steps)
    features.text_encoder   id of the dataset's cached text features ("" = the one prepared cache)

The stage's ``encoder_ids`` (saved in every checkpoint and compared on resume and by every evaluation) are
``{"text": text encoder id, "dataset": dataset_id, "normalizer": feature statistics digest}``: an evaluation of
motion from another dataset, or with other text features, is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from ml_collections import ConfigDict
from tqdm.auto import tqdm

from scemos_jax import fileio
from scemos_jax.config import ConfigError
from scemos_jax.data.segments import SegmentLoader, normalize_masked, segment_features, segment_index
from scemos_jax.features.cache import CacheError, find_text_cache
from scemos_jax.models.evaluator import EvaluatorConfig
from scemos_jax.training.evaluator_stage import EvaluatorStage, evaluator_context
from scemos_jax.training.planner_run import optim_config
from scemos_jax.training.restore import auto_overrides, restore_state, saved_config
from scemos_jax.training.tokenizer_run import _dataclass_from, normalizer_id

EMBED_BATCH = 64
R_PRECISION_REPEATS = 20


def dataset_id(ds) -> str:
    """``"sha256:<16 hex>"`` of the dataset's ``dataset.json``: which data (sequences, texts, splits) it is,
    wherever the folder lies."""
    return "sha256:" + hashlib.sha256((Path(ds.root) / "dataset.json").read_bytes()).hexdigest()[:16]


def text_cache_of(config: ConfigDict, ds):
    feats = config.get("features") or {}
    try:
        return find_text_cache(ds, feats.get("text_encoder", "") or None)
    except CacheError as e:
        raise CacheError(f"evaluator text features: {e}") from None


def make_stage(config: ConfigDict, dataset, *, text_cache=None) -> tuple[EvaluatorStage, dict]:
    """``(EvaluatorStage, context)`` for ``config`` on ``dataset`` (the ``stage_factory`` of ``train_main``)."""
    cfg = _dataclass_from(config.get("model"), EvaluatorConfig, "model")
    text = text_cache if text_cache is not None else text_cache_of(config, dataset)
    stage = EvaluatorStage(cfg, optim_config(config))
    stage.encoder_ids = {"text": text.encoder_id, "dataset": dataset_id(dataset),
                         "normalizer": normalizer_id(dataset.normalizer)}  # fmt: skip
    return stage, evaluator_context(text)


def make_loader(config: ConfigDict, dataset) -> SegmentLoader:
    return SegmentLoader(dataset, config.data.split, config.train.batch_size, seed=config.train.seed,
                         max_frames=int(config.model.max_frames), crop=True)  # fmt: skip


def train_evaluator_main(config_spec, workdir, overrides: Sequence[str] = (), *, progress: bool = True,
                         mesh=None) -> int:  # fmt: skip
    """What ``scemos train evaluator`` runs; returns the exit status (as the other stages)."""
    from scemos_jax.training.loop import train_main

    overrides = auto_overrides(config_spec, workdir, overrides, {"optim.total_steps": lambda c: c.train.steps})
    return train_main(make_stage, config_spec, workdir, overrides, loader_factory=make_loader, progress=progress,
                      mesh=mesh)  # fmt: skip


@dataclasses.dataclass
class Evaluator:
    """A trained evaluator bound to its dataset: embeds motions (features + frame masks) and the dataset's texts."""

    stage: EvaluatorStage
    state: object
    context: dict
    config: ConfigDict
    dataset: object
    workdir: Path

    def __post_init__(self):
        self._motion = jax.jit(self.stage.embed_motion)
        self._text = jax.jit(self.stage.embed_text)

    @property
    def max_frames(self) -> int:
        return self.stage.cfg.max_frames

    def check_dataset(self, ds, what: str) -> None:
        """Refuses motion of another dataset than the evaluator was trained on (``what`` names whose)."""
        have, want = dataset_id(ds), self.stage.encoder_ids["dataset"]
        if have != want:
            raise ConfigError(
                f"{self.workdir}: the evaluator was trained on the dataset {want} ({self.config.data.path}); "
                f"{what} uses {ds.root} ({have}). Train an evaluator on that dataset"
            )

    def embed_motions(self, features: np.ndarray, frames: np.ndarray, batch_size: int = EMBED_BATCH) -> np.ndarray:
        """Unit embeddings [N, E] of normalised features [N, L, 268] (L = max_frames) with frame masks [N, L]."""
        out = []
        for a in range(0, len(features), batch_size):
            f, m = features[a : a + batch_size], frames[a : a + batch_size]
            pad = batch_size - len(f)  # one compiled shape
            if pad:
                f = np.concatenate([f, np.zeros((pad, *f.shape[1:]), f.dtype)])
                m = np.concatenate([m, np.repeat(m[:1], pad, axis=0)])
            out.append(np.asarray(self._motion(self.state.params, f, m))[: batch_size - pad])
        return np.concatenate(out) if out else np.zeros((0, self.stage.cfg.embed_dim), np.float32)

    def embed_texts(self, text_ids: np.ndarray) -> np.ndarray:
        """Unit embeddings [N, E] of dataset texts (indices into Dataset.texts)."""
        ids = np.asarray(text_ids, np.int64)
        tok = np.asarray(self.context["text_tokens"])[ids]
        mask = np.asarray(self.context["text_mask"])[ids]
        return np.asarray(self._text(self.state.params, tok, mask))

    def embed_segments(self, segments: np.ndarray) -> np.ndarray:
        """Unit embeddings of ground-truth segments [N, >=3] (seq, start, end), cropped from their start."""
        out = []
        for a in range(0, len(segments), EMBED_BATCH):
            f, m = segment_features(self.dataset, segments[a : a + EMBED_BATCH], None, self.max_frames)
            out.append(self.embed_motions(normalize_masked(self.dataset.normalizer, f, m), m))
        return np.concatenate(out)


def load_evaluator(workdir: str | Path, *, step: int | None = None, dataset=None) -> Evaluator:
    """The trained evaluator of a ``scemos train evaluator`` run (latest checkpoint unless ``step``)."""
    from scemos_jax.data.format import load_dataset

    workdir = Path(workdir)
    config = saved_config(workdir, "evaluator")
    ds = load_dataset(config.data.path) if dataset is None else dataset
    stage, context = make_stage(config, ds)
    example = {"features": np.zeros((1, stage.cfg.max_frames, 268), np.float32),
               "frames": np.ones((1, stage.cfg.max_frames), bool), "text": np.zeros((1,), np.int32)}  # fmt: skip
    state, meta = restore_state(workdir, stage, example, context, step=step)
    if meta.get("encoders") != stage.encoder_ids:
        raise ConfigError(
            f"{workdir}: the evaluator was trained with {meta.get('encoders')}, but {ds.root} gives "
            f"{stage.encoder_ids} (another dataset or other text features)"
        )
    return Evaluator(stage, state, context, config, ds, workdir)


def eval_path(workdir: str | Path, split: str) -> Path:
    return Path(workdir) / f"eval_{split}.json"


def evaluate_evaluator(workdir: str | Path, split: str = "test", *, seed: int = 0, progress: bool = True,
                       write: bool = True) -> dict:  # fmt: skip
    """The evaluator's report on the ground truth of ``split`` (module docstring)."""
    from scemos_jax.evaluation import generation_metrics as gm

    t0 = time.perf_counter()
    ev = load_evaluator(workdir)
    segs = segment_index(ev.dataset, split)
    if len(segs) < 4:
        raise ValueError(f"{ev.dataset.root}: split {split!r} has {len(segs)} annotated segments; need >= 4")
    chunks = [segs[a : a + EMBED_BATCH] for a in range(0, len(segs), EMBED_BATCH)]
    m = np.concatenate([ev.embed_segments(c) for c in tqdm(chunks, desc=f"embed {split}", disable=not progress)])
    t = ev.embed_texts(segs[:, 3])
    record = {
        "workdir": str(workdir),
        "dataset": str(ev.dataset.root),
        "encoders": ev.stage.encoder_ids,
        "split": split,
        "step": int(ev.state.step),
        "num_segments": len(segs),
        "distinct_texts": len(np.unique(segs[:, 3])),
        "metrics": text_motion_metrics(m, t, segs[:, 3], seed=seed),
        "fid_half_split": half_split_fid(m, seed),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    record["metrics"]["diversity"] = gm.repeated(lambda rng: gm.diversity(m, 300, rng), R_PRECISION_REPEATS, seed)[
        "value"
    ]
    if write:
        fileio.write_json(eval_path(workdir, split), record)
    return record


def text_motion_metrics(motion_emb, text_emb, text_ids, *, seed: int = 0) -> dict:
    """R-precision top-1/2/3 (pools of 32, repeated with 95 % intervals) and MM-Dist of paired embeddings."""
    from scemos_jax.evaluation import generation_metrics as gm

    rp = gm.repeated(lambda rng: gm.r_precision(motion_emb, text_emb, text_ids, pool_size=32, top_k=3, rng=rng),
                     R_PRECISION_REPEATS, seed)  # fmt: skip
    return {"r_precision": rp, "mm_dist": gm.matching_score(motion_emb, text_emb)}


def half_split_fid(emb: np.ndarray, seed: int = 0) -> float | None:
    """FID between two random halves of one set of embeddings: the floor FID reaches at half this set's size
    (None for fewer than 4 embeddings)."""
    from scemos_jax.evaluation import generation_metrics as gm

    if len(emb) < 4:
        return None
    order = np.random.default_rng(seed).permutation(len(emb))
    half = len(emb) // 2
    return gm.frechet_distance(emb[order[:half]], emb[order[half:]])


def eval_evaluator_main(workdir, split: str = "test", *, batch_size=None, progress: bool = True) -> str:
    """What ``scemos eval evaluator`` runs: writes ``eval_<split>.json`` and prints the summary (``batch_size``
    is taken for the uniform ``scemos eval`` signature; segments are embedded in fixed batches of EMBED_BATCH)."""
    r = evaluate_evaluator(workdir, split, progress=progress)
    rp = r["metrics"]["r_precision"]
    line = (f"evaluator on {split} ground truth ({r['num_segments']} segments, {r['distinct_texts']} texts, step "
            f"{r['step']}): R-precision top-1 {rp['top1']['mean']:.3f} +- {rp['top1']['conf95']:.3f}, top-3 "
            f"{rp['top3']['mean']:.3f}, MM-Dist {r['metrics']['mm_dist']:.3f}, diversity "
            f"{r['metrics']['diversity']['mean']:.3f}, half-split FID {r['fid_half_split']:.3f}")  # fmt: skip
    print(line)
    print(f"wrote {eval_path(workdir, split)}")
    return line
