"""A2b: a 64 x 64 heightmap over +-1.2 m (the default 3.75 cm cells, a larger radius of interaction).

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/a2b_grid64.py:cpu --workdir runs/tokenizer/a2b_grid64 \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/a2b_grid64 --split test

Should show: close to ours.py (paper: 22.56 mm, 10.99 mm, contact 0.97, penetration 1.88 / 14.21 mm).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("A2b", arg)
