"""A4a: the heightmap features modulate the decoder (FiLM) instead of being concatenated to the codes.

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/a4a_film.py:cpu --workdir runs/tokenizer/a4a_film \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/a4a_film --split test

Should show: worse than ours.py on every metric (paper: 27.89 mm, 15.66 mm, contact 0.91, penetration 2.12 / 14.89 mm).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("A4a", arg)
