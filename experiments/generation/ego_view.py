"""Not a paper row: ours with the ego BEV view (top-down, turned with the body; scemos_jax/scene/bev.py) instead
of the room-corner camera, the lever of issue 10 for grounding the target in the view. Shares ours' tokenizer and
refiner; the planner is trained on ego views of the same world.

    python experiments/generation/pipeline.py --out runs/table1 --rows ego_view
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.generation.common import row_config


def get_config(arg=None):
    return row_config("ours, ego view", "ego", image_encoder="builtin-patchstats", view="ego",
                      shares={"tokenizer": "ours", "refiner": "ours"})  # fmt: skip
