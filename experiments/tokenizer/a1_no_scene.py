"""A1: the scene-agnostic VQ-VAE: the decoder sees no heightmap (a plain motion VQ-VAE).

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/a1_no_scene.py:cpu --workdir runs/tokenizer/a1_no_scene \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/a1_no_scene --split test

Should show: higher MPJPE, MPJVE and penetration than ours.py (paper: 25.89 mm, 15.98 mm, contact 0.86, penetration
4.43 / 18.91 mm).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("A1", arg)
