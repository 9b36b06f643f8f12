"""Goal accuracy against planner training steps (issue 10's curves), from one planner run's checkpoints.

    python experiments/generation/curves.py --run runs/table1/ego2000 --evaluator runs/table1/evaluator \
        --steps 500,1000,1500,2000 --heading random --out experiments/generation/results/curve-ego-steps.json

The run folder's planner must keep those checkpoints (``--config.train.keep_checkpoints``). For each step the
planner is restored at that checkpoint and ``scemos eval generation``'s evaluation runs on the test split; the
JSON holds, per step, the metrics that say whether motion reaches its target (goal accuracy, direction cosine,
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
    from scemos_jax.evaluation.generation_eval import evaluate_generation
    from scemos_jax.generation import Generator
    from scemos_jax.training.planner_run import load_planner

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--evaluator", type=Path, required=True)
    p.add_argument("--steps", required=True, help="comma-separated planner checkpoint steps")
    p.add_argument("--heading", default="random", choices=("gt", "random"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--label", default=None)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    base = Generator.load(args.run)
    points = []
    for step in (int(s) for s in args.steps.split(",")):
        t = time.perf_counter()
        plan_stage, plan_state, _ = load_planner(args.run / "planner", step=step)
        gen = Generator((base.tok_stage, base.tok_state), (plan_stage, plan_state), (base.ref_stage, base.ref_state),
                        dataset=base.dataset, run=args.run)  # fmt: skip
        rec = evaluate_generation(args.run, args.evaluator, heading=args.heading, seed=args.seed, generator=gen,
                                  progress=False)  # fmt: skip
        m = rec["metrics"]
        points.append({"step": step, **{k: m[k] for k in KEYS}, "r_precision_top1": m["r_precision"]["top1"]["mean"],
                       "goal_samples": m["goal_samples"]})  # fmt: skip
        print(
            f"step {step}: " + ", ".join(f"{k} {points[-1][k]}" for k in KEYS) + f" ({time.perf_counter() - t:.0f} s)"
        )
    fileio.write_json(args.out, {"run": str(args.run), "label": args.label or args.run.name, "heading": args.heading,
                             "seed": args.seed, "dataset": str(base.dataset.root), "points": points})  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
