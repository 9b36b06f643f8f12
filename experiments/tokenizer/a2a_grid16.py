"""A2a: a 16 x 16 heightmap over +-0.3 m (the default 3.75 cm cells, a smaller radius of interaction).

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/a2a_grid16.py:cpu --workdir runs/tokenizer/a2a_grid16 \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/a2a_grid16 --split test

Should show: close to ours.py, slightly worse MPJVE and penetration (paper: 21.48 mm, 11.02 mm, contact 0.98,
penetration 2.12 / 15.01 mm).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("A2a", arg)
