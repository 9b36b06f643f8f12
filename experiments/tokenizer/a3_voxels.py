"""A3: a 32 x 32 x 16 voxel occupancy grid (0-2 m) replaces the heightmap.

Paper Table 2 row; run (``:cpu`` is the README's CPU experiment, ``:tiny`` a smoke run, no argument the paper size)::

    scemos train tokenizer --config experiments/tokenizer/a3_voxels.py:cpu --workdir runs/tokenizer/a3_voxels \
        --config.data.path=DATASET_DIR
    scemos eval tokenizer --workdir runs/tokenizer/a3_voxels --split test

Should show: MPJPE about as good as ours.py but worse MPJVE and penetration (paper: 21.32 mm, 12.39 mm, contact 0.92,
penetration 3.88 / 16.95 mm).
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding ``experiments/``
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from experiments.tokenizer.common import experiment_config  # noqa: E402


def get_config(arg=None):
    return experiment_config("A3", arg)
