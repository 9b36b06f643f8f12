"""Not a paper row: ours with the refiner replacing the whole root trajectory, pelvis height included (the
generation default replaces only its ground-plane motion; this row is the measurement that chose it).

    python experiments/generation/pipeline.py --out runs/table1 --rows ours_refine_all
    # = scemos eval generation --run runs/table1/ours --refine-mode all ...
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.generation.common import row_config


def get_config(arg=None):
    return row_config("ours, refiner replaces the whole root", "ours", refine="all", image_encoder="builtin-patchstats",
                      shares={"tokenizer": "ours", "planner": "ours", "refiner": "ours"})  # fmt: skip
