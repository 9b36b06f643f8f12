"""Goal accuracy against planner training steps or training rooms (issue 10's curves).

    python experiments/generation/curves.py --run runs/table1/ego2000 --evaluator runs/table1/evaluator \
        --steps 500,1000,1500,2000 --heading random --out experiments/generation/results/curve-ego-steps.json
    python experiments/generation/curves.py --run runs/recipe/run-rooms4,runs/recipe/run-rooms8 \
        --evaluator runs/recipe/evaluator --heading random --out experiments/generation/results/curve-rooms.json

With ``--steps`` the one run folder's planner is restored at each of those checkpoints (it must keep them:
``--config.train.keep_checkpoints``); without it each run folder given (comma-separated, e.g. planners trained
on the first N rooms with ``--config.data.max_scenes=N``) is evaluated at its last checkpoint. Each point is
``scemos eval generation``'s evaluation on the test split; the JSON holds, per point, the planner's step and
training rooms and the metrics that say whether motion reaches its target (goal accuracy, direction cosine,
scene violations, R-precision). ``make_tables.py`` turns the committed curve files into a table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
KEYS = ("goal_accuracy", "goal_accuracy_object", "direction_cosine", "scene_violations", "goal_distance_m")


def main(argv=None) -> int:
    from scemos_jax import fileio
    from scemos_jax.evaluation.generation_eval import evaluate_generation, planner_rooms
    from scemos_jax.generation import Generator
    from scemos_jax.training.planner_run import load_planner

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a run folder, or comma-separated run folders without --steps")
    p.add_argument("--evaluator", type=Path, required=True)
    p.add_argument("--steps", default=None, help="comma-separated planner checkpoint steps of the one run")
    p.add_argument("--heading", default="random", choices=("gt", "random"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--label", default=None)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    runs = [Path(r) for r in args.run.split(",")]
    if args.steps is not None and len(runs) != 1:
        p.error("--steps takes one run folder")
    base = Generator.load(runs[0])
    if args.steps is not None:
        points = [(runs[0], int(s)) for s in args.steps.split(",")]
    else:
        points = [(run, None) for run in runs]
    out = []
    for run, step in points:
        t = time.perf_counter()
        if step is None:
            gen = base if run == runs[0] else Generator.load(run)
        else:
            gen = Generator((base.tok_stage, base.tok_state), load_planner(run / "planner", step=step)[:2],
                            (base.ref_stage, base.ref_state), dataset=base.dataset, run=run)  # fmt: skip
        if gen.dataset.root != base.dataset.root:
            p.error(f"{run}: trained on {gen.dataset.root}, not on the first run's {base.dataset.root}")
        rec = evaluate_generation(run, args.evaluator, heading=args.heading, seed=args.seed, generator=gen,
                                  progress=False)  # fmt: skip
        m = rec["metrics"]
        out.append({"run": str(run), "step": rec["planner_step"], "rooms": planner_rooms(run, gen.dataset),
                    **{k: m[k] for k in KEYS}, "r_precision_top1": m["r_precision"]["top1"]["mean"],
                    "goal_samples": m["goal_samples"]})  # fmt: skip
        print(f"{run} step {out[-1]['step']} ({out[-1]['rooms']} rooms): "
              + ", ".join(f"{k} {out[-1][k]}" for k in KEYS) + f" ({time.perf_counter() - t:.0f} s)")  # fmt: skip
    fileio.write_json(args.out, {"run": args.run, "label": args.label or runs[0].name, "heading": args.heading,
                                 "seed": args.seed, "dataset": str(base.dataset.root), "points": out})  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
