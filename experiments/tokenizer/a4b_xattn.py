"""A4b: each token cross-attends over its heightmap's 4 x 4 spatial features instead of concatenation.

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/a4b_xattn.py:cpu --workdir runs/tokenizer/a4b_xattn \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/a4b_xattn --split test

Should show: worse than ours.py (paper: 22.86 mm, 13.24 mm, contact 0.97, penetration 2.25 / 15.01 mm).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("A4b", arg)
