"""The text-motion evaluator (after Guo et al. 2022, HumanML3D) trained on a dataset's annotated segments.

Train it once per dataset, then score generated motion against it (``scemos eval generation``)::

    scemos train evaluator --config experiments/evaluator/default.py:cpu --workdir RUN/evaluator \
        --config.data.path=DATASET_DIR           # DATASET_DIR prepared with `scemos data prepare`
    scemos eval evaluator --workdir RUN/evaluator --split test     # its ceiling: R-precision of real motions

Arguments: none or ``"paper"`` -- width 512, 4 conv blocks, 512-d embeddings, batch 128, 20k steps (our choice
for TRUMANS-size data; HumanML3D's evaluator is a GRU pair trained for ~200 epochs); ``"cpu"`` -- width 128,
2 blocks after a 4x temporal downsampling, 128-d embeddings, dropout 0.2, batch 32, 500 steps (~0.5 s a step;
longer overfits the few hundred annotated segments of a CPU-size world: on the 16-room world, test R-precision
top-1 0.33 after 500 steps, 0.23 after 1000);
``"tiny"`` -- a toy for tests (seconds).
Segments are cropped to ``model.max_frames`` = 240 frames (12 s at 20 fps; three generation segments).

Should show (``:cpu`` on the 16-room world of experiments/generation/pipeline.py): in-batch retrieval accuracy
on train rising to ~0.5, and a test-split R-precision top-3 well above the 3/32 of chance (the motion alone
cannot tell a red chair from a blue one: texts that differ only in the object's colour are ties to it).
"""

import dataclasses

from ml_collections import ConfigDict

from scemos_jax.config import base_config
from scemos_jax.models.evaluator import EvaluatorConfig
from scemos_jax.training.optim import OptimConfig

ARGS = (None, "paper", "cpu", "tiny")
_SIZES = {
    "paper": {
        "model": {"width": 512, "num_blocks": 4, "text_width": 512, "embed_dim": 512},
        "optim": {"lr": 3e-4, "warmup_steps": 500},
        "train": {"steps": 20_000, "batch_size": 128, "log_every": 100, "ckpt_every": 2000},
    },
    "cpu": {
        "model": {"dropout": 0.2},
        "optim": {"lr": 5e-4, "warmup_steps": 100, "weight_decay": 0.05},
        "train": {"steps": 500, "batch_size": 32, "log_every": 50, "ckpt_every": 250},
    },
    "tiny": {
        "model": {"width": 16, "num_blocks": 1, "kernel_size": 3, "text_width": 16, "embed_dim": 8, "max_frames": 96},
        "optim": {"lr": 1e-3, "warmup_steps": 1},
        "train": {"steps": 4, "batch_size": 4, "log_every": 2, "ckpt_every": 2},
    },
}


def get_config(arg=None):
    if arg not in ARGS:
        raise ValueError(f"unknown config argument {arg!r}; expected one of {[a for a in ARGS if a]} or none")
    size = _SIZES["paper" if arg is None else arg]
    optim = dataclasses.asdict(OptimConfig.cosine())
    optim.update(size["optim"], total_steps=0)  # 0: the run's train.steps, fixed when it starts
    c = base_config()
    c.name = "evaluator"
    c.model = ConfigDict(dataclasses.asdict(EvaluatorConfig(**size["model"])))
    c.optim = ConfigDict(optim)
    c.features = ConfigDict({"text_encoder": ""})  # "": the dataset's one prepared text cache
    c.train.update(size["train"])
    return c
