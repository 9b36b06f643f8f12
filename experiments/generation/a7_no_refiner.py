"""Table 1, A7: ours without the trajectory refiner (the same run folder, generated with --no-refine).

    python experiments/generation/pipeline.py --out runs/table1 --rows a7
    # = scemos eval generation --run runs/table1/ours --no-refine ...

Paper: more foot skating / lower physical plausibility than ours.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.generation.common import row_config


def get_config(arg=None):
    return row_config("A7: no refiner", "ours", refine=False, image_encoder="builtin-patchstats",
                      shares={"tokenizer": "ours", "planner": "ours", "refiner": "ours"})  # fmt: skip
