"""The trajectory refinement module R of the paper (SceMoS Sec. 3.4): 1D temporal convolutions from the local joint
features to the root trajectory, L1 on root positions (m) and velocities (m/s), lambda_r = lambda_v = 1.

Run it beside the tokenizer (it takes the tokenizer's dataset and so its feature statistics)::

    scemos train refiner --config experiments/refiner/default.py:demo --workdir RUN/refiner
    # or on any dataset: ... --config.data.path=DATASET_DIR

Arguments: none or ``"paper"`` -- 256 channels, 2 residual blocks of kernel 5 (receptive field 21 frames =
1.05 s), batch 64, AdamW 1e-3 with a 200-step warm-up and cosine decay over 20k steps (the paper gives only
lambda_r = lambda_v = 1; the rest is ours); ``"demo"`` -- 128 channels, batch 32, 1500 steps (~0.15 CPU-seconds
a step: about 2-3 minutes on 2 free CPU cores); ``"tiny"`` -- a toy for tests and smoke runs (seconds).

Should show (``:demo`` on the 8-scene world of ``scemos demo``): the root position error (mean L1 over frames
and axes, metres) falls from about 0.15 m after 100 steps to about 1.2 cm on train and 0.5 cm on val; the root
velocity error to about 0.008 m/s.
"""

import dataclasses

from ml_collections import ConfigDict

from scemos_jax.config import base_config
from scemos_jax.models.refiner import RefinerConfig
from scemos_jax.training.optim import OptimConfig

ARGS = (None, "paper", "demo", "tiny")
_SIZES = {
    "paper": {
        "model": {},
        "optim": {"lr": 1e-3, "warmup_steps": 200},
        "train": {"steps": 20_000, "batch_size": 64, "log_every": 100, "ckpt_every": 2000},
    },
    "demo": {
        "model": {"channels": 128},
        "optim": {"lr": 1e-3, "warmup_steps": 100},
        "train": {"steps": 1500, "batch_size": 32, "log_every": 100, "ckpt_every": 500},
    },
    "tiny": {
        "model": {"channels": 16, "num_blocks": 1, "kernel_size": 3},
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
    c.name = "refiner"
    c.model = ConfigDict(dataclasses.asdict(RefinerConfig(**size["model"])))
    c.optim = ConfigDict(optim)
    c.train.update(size["train"])
    c.data.path = ""  # "": the dataset of RUN/tokenizer beside the refiner's workdir RUN/refiner
    return c
