"""Table 1, ours: scene-aware tokenizer (32x32 heightmap), BEV-conditioned planner, trajectory refiner.

    python experiments/generation/pipeline.py --out runs/table1 --rows ours
    # = scemos train tokenizer --config experiments/tokenizer/ours.py:cpu --workdir runs/table1/ours/tokenizer ...
    #   scemos train planner / refiner ..., then
    #   scemos eval generation --run runs/table1/ours --evaluator runs/table1/evaluator --heading gt|random ...

Paper (TRUMANS): FID 0.31, contact 0.98; goal accuracy 0.62, R-precision 0.58 (Table A.2).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.generation.common import EXP, row_config


def get_config(arg=None):
    return row_config("ours", "ours", tokenizer=f"{EXP}/tokenizer/ours.py:cpu", image_encoder="builtin-patchstats",
                      refiner=f"{EXP}/refiner/default.py:demo")  # fmt: skip
