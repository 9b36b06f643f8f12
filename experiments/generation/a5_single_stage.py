"""Table 1, A5 (single stage): the BEV-conditioned planner over the scene-agnostic tokenizer (A1), so the scene
reaches the motion only through the planner's view; the paper gives no more detail than "removing the two-stage
setup", and this is our reading of it. Shares ours' refiner.

    python experiments/generation/pipeline.py --out runs/table1 --rows a5

Paper: degrades fidelity and contact against ours.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.generation.common import EXP, row_config


def get_config(arg=None):
    return row_config("A5: single stage", "a5", tokenizer=f"{EXP}/tokenizer/a1_no_scene.py:cpu",
                      image_encoder="builtin-patchstats", shares={"refiner": "ours"})  # fmt: skip
