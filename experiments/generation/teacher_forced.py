"""Teacher-forced accuracy of a run's planner on the windows of training rooms against unseen rooms (issue 10's
step (c): does the planner learn or memorise?).

    python experiments/generation/teacher_forced.py --run runs/table1/ours --label ours \
        --out experiments/generation/results/teacher-forced-ours.json

For each split the planner's loss and next-token accuracy with the true previous tokens (no dropout, no CFG
dropping) over every window that has a text, with the features the planner was trained on. A planner with the
goal head (``model.goal_weight > 0``) also reports ``goal_error_m``, the mean distance between its predicted and
the true body-frame position of the target, beside ``goal_error_constant_m``, the error of always predicting the
training windows' mean goal (what a head that ignores the text and the view would score).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import jax
    import numpy as np

    from scemos_jax import fileio
    from scemos_jax.data.format import load_dataset
    from scemos_jax.data.planner_data import PlannerLoader
    from scemos_jax.training.loop import array_fields
    from scemos_jax.training.planner_run import load_planner, planner_caches, split_tokens

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--label", default=None)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    stage, state, config = load_planner(args.run / "planner")
    ds = load_dataset(config.data.path)
    text, views = planner_caches(config, ds)
    step = jax.jit(stage.eval_step)
    out = {"run": str(args.run), "label": args.label or args.run.name, "planner_step": int(state.step), "splits": {}}
    mean_goal = None
    for split in ("train", "val", "test"):
        tokens = split_tokens(args.run / "tokenizer", ds, split, config.data.stride, step=config.tokenizer_step)
        loader = PlannerLoader(ds, split, 32, tokens=tokens, text=text, views=views, text_input=stage.cfg.text_input,
                               length=config.data.window, stride=config.data.stride, shuffle=False,
                               drop_remainder=False, repeat=False)  # fmt: skip
        sums, n, n_goal = {}, 0, 0
        for batch in loader:
            m = jax.device_get(step(state.params, array_fields(batch)))
            k, kg = int(batch["mask"].sum()), int((batch["mask"] & batch["goal_mask"]).sum())
            for key, v in m.items():  # goal metrics are means over the rows with a goal, the others over all
                sums[key] = sums.get(key, 0.0) + float(v) * (kg if key.startswith("goal") else k)
            n, n_goal = n + k, n_goal + kg
        out["splits"][split] = {"windows": n, **{k: v / max(n_goal if k.startswith("goal") else n, 1)
                                                 for k, v in sums.items()}}  # fmt: skip
        goals = loader.goals[loader.has_goal]
        if stage.cfg.goal_weight > 0 and len(goals):
            mean_goal = goals.mean(0) if mean_goal is None else mean_goal  # the train split comes first
            out["splits"][split]["goal_error_constant_m"] = float(np.linalg.norm(goals - mean_goal, axis=1).mean())
        print(split, out["splits"][split])
    fileio.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
