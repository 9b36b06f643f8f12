"""The global motion planner of the paper (SceMoS Sec. 3.2 / 4.1): a causal transformer over the tokenizer's codes,
conditioned on the cached text-encoder states and the BEV view features (+ 4 pose channels per patch).

Run it after the tokenizer, in the same run folder (the planner reads ``RUN/tokenizer`` and its dataset)::

    scemos train tokenizer --config experiments/tokenizer/ours.py:cpu --workdir RUN/tokenizer \
        --config.data.path=DATASET_DIR          # DATASET_DIR prepared with `scemos data prepare`
    scemos train planner --config experiments/planner/default.py:demo --workdir RUN/planner

Arguments: none or ``"paper"`` -- 8 layers, 8 heads, width 512, batch 32, 20 tokens after a start token, prefix
conditioning with CFG dropout 0.1 (AdamW 2e-4, warm-up 1000, cosine decay over the run; the paper gives no step
count, 200k is ours); ``"demo"`` -- 4 layers of width 128, batch 32, 300 steps (~0.8 CPU-seconds a step: about
3-4 minutes on 2 free CPU cores); ``"tiny"`` -- a 1-layer toy for tests and smoke runs (seconds). The vocabulary
(K codes, 20 tokens), text_dim and image_dim come from the tokenizer run and the feature caches
(scemos_jax/training/planner_run.py).

Should show (``:demo`` on the 8-scene world of ``scemos demo`` after the tokenizer's ``:cpu`` run): the
teacher-forced loss falls from ln(K + 3) = 5.56 to about 1.1 nats on train and 2.7 on val, where a model of
the code frequencies alone scores 5.5.
"""

import dataclasses

from ml_collections import ConfigDict

from scemos_jax.config import base_config
from scemos_jax.models.planner import PlannerConfig
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.planner_run import DERIVED_FIELDS

ARGS = (None, "paper", "demo", "tiny")
_SIZES = {
    "paper": {
        "model": {},
        "optim": {},
        "train": {"steps": 200_000, "batch_size": 32, "log_every": 100, "ckpt_every": 5000},
    },
    "demo": {
        "model": {"num_layers": 4, "num_heads": 4, "width": 128},
        "optim": {"lr": 1e-3, "warmup_steps": 50},
        "train": {"steps": 300, "batch_size": 32, "log_every": 25, "ckpt_every": 100},
    },
    "tiny": {
        "model": {"num_layers": 1, "num_heads": 2, "width": 32, "mlp_ratio": 2},
        "optim": {"lr": 1e-3, "warmup_steps": 1},
        "train": {"steps": 4, "batch_size": 4, "log_every": 2, "ckpt_every": 2},
    },
}


def get_config(arg=None):
    if arg not in ARGS:
        raise ValueError(f"unknown config argument {arg!r}; expected one of {[a for a in ARGS if a]} or none")
    size = _SIZES["paper" if arg is None else arg]
    model = {k: v for k, v in dataclasses.asdict(PlannerConfig(**size["model"])).items() if k not in DERIVED_FIELDS}
    optim = dataclasses.asdict(OptimConfig.cosine())
    optim.update(size["optim"], total_steps=0)  # 0: the run's train.steps, fixed when it starts
    c = base_config()
    c.name = "planner"
    c.tokenizer_workdir = ""  # "": RUN/tokenizer beside the planner's workdir RUN/planner
    c.tokenizer_step = 0  # 0: its latest checkpoint when the run starts
    # "": the dataset's one prepared cache; view "corner" (the paper's) or "ego" (scemos data prepare --view)
    c.features = ConfigDict({"text_encoder": "", "image_encoder": "", "view": ""})
    c.model = ConfigDict(model)
    c.optim = ConfigDict(optim)
    c.train.update(size["train"])
    c.data.path = ""  # "": the tokenizer's dataset
    # a `scemos data grounding` file: extra (ego view, text, target) examples for model.goal_head="view"
    c.data.grounding = ""
    # 0: every room of data.split; N: only its first N rooms (the curve against the number of training rooms)
    c.data.max_scenes = 0
    return c
