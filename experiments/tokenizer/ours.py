"""The scene-aware VQ-VAE of the paper (SceMoS): 32 x 32 heightmap over +-0.6 m, concatenated per token.

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/ours.py:cpu --workdir runs/tokenizer/ours \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/ours --split test

Should show: the best MPJVE, contact and penetration of the table and an MPJPE near the best (paper:
MPJPE 21.88 mm, MPJVE 10.45 mm, contact 0.99, penetration 1.83 / 14.23 mm mean / max).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("full", arg)
