"""Shared builder of the tokenizer experiment configs (paper Table 2 rows; one file per row beside this one).

``experiment_config(variant, arg)`` gives the ConfigDict that ``scemos train tokenizer`` and
``scemos eval tokenizer`` read (fields: :mod:`scemos_jax.training.tokenizer_run`). ``variant`` is a
:meth:`TokenizerConfig.ablation` name ("full" for ours, "A1", "A2a", "A2b", "A3", "A4a", "A4b"); ``arg`` picks
the run size:

* None or ``"paper"`` — the paper (Sec. 4.1): K = 1024 codes of dim 512, width 512, 80 frames -> 20 tokens,
  Adam lr 1e-5, batch 128, ~700k iterations, lambda_rec 1, beta 0.1, heightmap 32 x 32 over +-0.6 m.
* ``"cpu"`` — the size of the CPU experiment in README.md: width 128, K = 256 codes of dim 128, scene encoder with
  16 base channels (the patch stem's 64 features per 8 x 8 patch: lossless; results/stem-*.json, measured with
  stem_compare.py, against the 4 channels this size had with the conv stem) and 32-d token features, batch 16,
  Adam lr 2e-4, CPU_STEPS steps: a few minutes on 2 cores (bench_tokenizer.py). The variant-defining fields
  (cue type, grid size and radius, fusion) are the paper's.
* ``"tiny"`` — a few steps at toy width for tests and smoke runs (seconds on a CPU).

``data.path`` defaults to ``demo_out/world`` (the world ``scemos demo`` writes); pass
``--config.data.path=DIR`` for another dataset (``scemos data synth --out DIR`` builds one).
"""

from __future__ import annotations

import dataclasses

from ml_collections import ConfigDict

from scemos_jax.config import base_config
from scemos_jax.models.tokenizer import TokenizerConfig
from scemos_jax.training.optim import OptimConfig

ARGS = (None, "paper", "cpu", "tiny")
ROW_NAMES = {
    "full": "ours",
    "A1": "A1: scene-agnostic",
    "A2a": "A2a: heightmap 16x16",
    "A2b": "A2b: heightmap 64x64",
    "A3": "A3: voxel occupancy",
    "A4a": "A4a: FiLM",
    "A4b": "A4b: cross-attention",
}
DEFAULT_DATA = "demo_out/world"
CPU_STEPS = 1000

# Run sizes: model fields (TokenizerConfig), optimiser fields (OptimConfig) and train fields.
_SIZES = {
    "paper": {
        "model": {},
        "optim": {"lr": 1e-5},
        "train": {"steps": 700_000, "batch_size": 128, "log_every": 100, "ckpt_every": 5000},
        "eval_batch": 128,
    },
    "cpu": {
        "model": {"width": 128, "codebook_size": 256, "code_dim": 128, "scene_channels": 16, "scene_dim": 32},
        "optim": {"lr": 2e-4},
        "train": {"steps": CPU_STEPS, "batch_size": 16, "log_every": 100, "ckpt_every": 500},
        "eval_batch": 64,
    },
    "tiny": {
        "model": {"width": 32, "codebook_size": 32, "code_dim": 16, "depth": 1, "scene_channels": 4, "scene_dim": 8},
        "optim": {"lr": 1e-3},
        "train": {"steps": 4, "batch_size": 4, "log_every": 2, "ckpt_every": 2},
        "eval_batch": 4,
    },
}


def experiment_config(variant: str, arg: str | None = None) -> ConfigDict:
    """The config of tokenizer ``variant`` at run size ``arg`` (module docstring)."""
    if arg not in ARGS:
        raise ValueError(f"unknown config argument {arg!r}; expected one of {[a for a in ARGS if a]} or none")
    size = _SIZES["paper" if arg is None else arg]
    model = TokenizerConfig.ablation(variant, **size["model"])
    c = base_config()
    c.name = ROW_NAMES[variant]
    c.variant = variant
    c.model = ConfigDict(dataclasses.asdict(model))
    c.optim = ConfigDict(dataclasses.asdict(OptimConfig(**size["optim"])))
    c.train.update(size["train"])
    c.data.path = DEFAULT_DATA
    c.data.window = model.window
    c.scene = ConfigDict({"raster_cell": 0.02, "occupancy_cell": 0.05, "cache_dir": ""})
    c.eval = ConfigDict(
        {
            "split": "test",
            "batch_size": size["eval_batch"],
            "contact_tol": 0.05,  # metres: a foot sole this close to the surface is in contact
            "samples_per_bone": 5,  # body-point model of the penetration metric
            "penetration_max_depth": 0.0,  # metres; 0 = exact 2.5D rule (no overhang allowance)
        }
    )
    return c
