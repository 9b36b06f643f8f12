"""Table 1's A5 and A6 rows at the CPU recipe's scale: a finished ``scemos demo --size cpu`` run with one stage
swapped, on the same world, scored by the same evaluator.

    python experiments/generation/recipe_rows.py --run runs/cpu60 --row a5 --out runs/cpu60-a5 \
        [--results experiments/generation/results/demo-cpu-rooms60-distinct-a5.json]

- ``a5`` (single stage): the recipe's planner over the scene-agnostic tokenizer (A1, experiments/tokenizer/
  a1_no_scene.py:cpu), so the scene reaches the motion only through the planner's view; the same image features
  and grounding examples;
- ``a6`` (another image encoder): the recipe on EfficientNet-Lite0 (ImageNet) view features instead of DINOv2's,
  with its own grounding examples (they hold the encoder's features) and its own planner, tokenizer as the run's.

The new run folder links the run's world (its cue cache gains the new encoder's views, keyed by encoder) and
copies what the row shares: the refiner and the evaluator always (so FID and R-precision are measured in the same
embedding), the grounding examples for A5, the tokenizer for A6. Then it is ``scemos demo``'s own code
(``run_demo``) with the row's one field changed, so it resumes like the demo and writes its ``report.json``, the
``demo-*.json`` file that experiments/generation/make_tables.py reads (``--results`` copies it there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

ROWS = {
    "a5": {"tokenizer": "experiments/tokenizer/a1_no_scene.py:cpu"},
    "a6": {"image_encoder": "efficientnet-lite0"},
}
# what each row takes from the finished run: its own stages are trained again
SHARED = {"a5": ("world", "evaluator", "run/refiner", "grounding.npz", "grounding_tune.npz"),
          "a6": ("world", "evaluator", "run/refiner", "run/tokenizer")}  # fmt: skip


def row_config(run: Path, row: str):
    """The finished run's DemoConfig with the row's field changed."""
    from scemos_jax.demo import DemoConfig

    report = run / "report.json"
    if not report.exists():
        raise FileNotFoundError(f"{report}: not found; finish `scemos demo --out {run}` first")
    config = json.loads(report.read_text())["config"]
    fields = {f.name for f in dataclasses.fields(DemoConfig)}
    return DemoConfig(**{**{k: v for k, v in config.items() if k in fields}, **ROWS[row]})


def share(run: Path, out: Path, row: str) -> None:
    """Link the world, copy the other shared parts (a copy keeps the run untouched by the row's resumed steps)."""
    for part in SHARED[row]:
        src, dest = run / part, out / part
        if dest.exists() or dest.is_symlink():
            continue
        if not src.exists():
            raise FileNotFoundError(f"{src}: not found; the run at {run} is not a finished `scemos demo` run")
        dest.parent.mkdir(parents=True, exist_ok=True)
        if part == "world":
            os.symlink(src.resolve(), dest)
        elif src.is_dir():
            shutil.copytree(src, dest)
        else:
            shutil.copy2(src, dest)


def mark_shared(report_path: Path, run: Path, row: str) -> dict:
    """Record in the row's report what it took from the run (its wall time leaves those stages out)."""
    from scemos_jax.fileio import write_json

    report = json.loads(report_path.read_text())
    report["shared"] = {"run": str(run), "row": row, "parts": list(SHARED[row])}
    write_json(report_path, report)
    return report


def main(argv=None) -> int:
    from scemos_jax.demo import run_demo
    from scemos_jax.fileio import write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a finished `scemos demo --size cpu` run folder")
    p.add_argument("--row", choices=tuple(ROWS), required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--results", type=Path, default=None, help="copy the row's report.json here")
    args = p.parse_args(argv)
    if args.out.resolve() == args.run.resolve():
        raise SystemExit(f"recipe_rows.py: --out must differ from --run ({args.run})")
    cfg = row_config(args.run, args.row)
    args.out.mkdir(parents=True, exist_ok=True)
    share(args.run, args.out, args.row)
    run_demo(args.out, cfg)
    report = mark_shared(args.out / "report.json", args.run, args.row)
    if args.results:
        write_json(args.results, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
