"""The Table 1 pipeline at CPU size: one world, the run folder of every row, the evaluator and the evaluations.

    python experiments/generation/pipeline.py --out runs/table1 [--scenes 16] [--seed 0]
        [--rows ours,a5_single_stage,a6_efficientnet,a7_no_refiner] [--skip-eval] [--results DIR]

Every step resumes (a finished step is skipped, an interrupted training run continues from its checkpoint), so
re-running the same command finishes the job. The rows are the files beside this one (common.py says what a
row holds). Layout under ``--out``::

    world/                        the synthetic world (scemos data synth), prepared (rasters, views, texts)
    <row folder>/{tokenizer,planner,refiner}/   a row's run folder (shared stages are linked or copied)
    evaluator/                    the text-motion evaluator (scemos train evaluator) and its eval_test.json
    eval/<row>-<gt|random>.json   scemos eval generation outputs, copied to --results (committed)

Every command is printed as it runs, so any step can be repeated by hand.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
HERE = Path(__file__).resolve().parent
EXP = ROOT / "experiments"
ROWS = ("ours", "a5_single_stage", "a6_efficientnet", "a7_no_refiner", "ours_refine_all", "ego_view")


def log(msg: str) -> None:
    print(f"[table1 {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def scemos(*args) -> None:
    log("$ scemos " + " ".join(map(str, args)))
    subprocess.run([sys.executable, "-m", "scemos_jax.cli", *map(str, args)], check=True, cwd=ROOT)


def train(stage: str, config: str, workdir: Path, steps: int, *overrides: str) -> None:
    """``scemos train`` unless the workdir already holds a checkpoint at ``steps`` (0: the config's)."""
    from scemos_jax.config import load_config
    from scemos_jax.training.restore import checkpoint_steps

    steps = steps or int(load_config(str(ROOT / config)).train.steps)
    done = checkpoint_steps(workdir)
    if done and done[-1] >= steps:
        log(f"{workdir} is trained to step {steps}")
        return
    scemos("train", stage, "--config", ROOT / config, "--workdir", workdir, f"--config.train.steps={steps}",
           *overrides, "--no-progress")  # fmt: skip


def share(out: Path, row, stage: str, link: bool) -> None:
    """A stage another row trained: a relative link (tokenizer: its token cache stays in one place) or a copy."""
    dest, src = out / row.folder / stage, out / row.shares[stage] / stage
    if dest.exists() or dest.is_symlink() or row.shares[stage] == row.folder:
        return
    dest.parent.mkdir(parents=True, exist_ok=True)
    if link:
        os.symlink(os.path.relpath(src, dest.parent), dest)
    else:
        shutil.copytree(src, dest)


def main(argv=None) -> int:
    from scemos_jax.config import load_config
    from scemos_jax.features.encoders import make_image_encoder

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/table1"))
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--sequences-per-scene", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rows", default=",".join(ROWS))
    p.add_argument("--tokenizer-steps", type=int, default=1000)
    p.add_argument("--planner-steps", type=int, default=600)
    p.add_argument("--refiner-steps", type=int, default=600)
    p.add_argument("--evaluator-steps", type=int, default=0, help="0: the evaluator config's")
    p.add_argument("--samples", type=int, default=0, help="eval: test annotations (0 = all)")
    p.add_argument("--skip-eval", action="store_true")
    p.add_argument("--results", type=Path, default=HERE / "results", help="where the eval JSONs are copied")
    args = p.parse_args(argv)
    out = args.out.resolve()
    world = out / "world"
    out.mkdir(parents=True, exist_ok=True)
    rows = [(r, load_config(str(HERE / f"{r}.py"))) for r in args.rows.split(",")]

    if not (world / "dataset.json").exists():
        scemos("data", "synth", "--out", world, "--scenes", args.scenes, "--sequences-per-scene",
               args.sequences_per_scene, "--seed", args.seed)  # fmt: skip
    d = f"--config.data.path={world}"
    for _, row in sorted(rows, key=lambda r: bool(r[1].shares)):  # rows that share stages after the others
        if row.tokenizer:
            train("tokenizer", row.tokenizer, out / row.folder / "tokenizer", args.tokenizer_steps, d)
        elif "tokenizer" in row.shares:
            share(out, row, "tokenizer", link=True)
        if "planner" not in row.shares:
            encoder = make_image_encoder(row.image_encoder or None)
            scemos("data", "prepare", world, *(["--image-encoder", row.image_encoder] if row.image_encoder else []),
                   "--view", row.view)  # fmt: skip
            train("planner", row.planner, out / row.folder / "planner", args.planner_steps,
                  f"--config.features.image_encoder={encoder.id}", f"--config.features.view={row.view}")  # fmt: skip
        if row.refiner:
            train("refiner", row.refiner, out / row.folder / "refiner", args.refiner_steps)
        elif "refiner" in row.shares:
            share(out, row, "refiner", link=False)
    train("evaluator", "experiments/evaluator/default.py:cpu", out / "evaluator", args.evaluator_steps, d)
    if not (out / "evaluator" / "eval_test.json").exists():
        scemos("eval", "evaluator", "--workdir", out / "evaluator", "--split", "test")
    if args.skip_eval:
        return 0
    args.results.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "evaluator" / "eval_test.json", args.results / "evaluator-test.json")
    tok = out / "ours" / "tokenizer"  # Table 2's A7 row: the reconstruction with and without the refiner
    refiner = ("--refiner", out / "ours" / "refiner")
    for suffix, extra in (("", ()), ("_refined", refiner), ("_refined_xz", (*refiner, "--refine-mode", "horizontal"))):
        if not (tok / f"eval_test{suffix}.json").exists():
            scemos("eval", "tokenizer", "--workdir", tok, "--split", "test", *extra, "--no-progress")
        shutil.copyfile(
            tok / f"eval_test{suffix}.json", args.results / f"tokenizer-ours-test{suffix.replace('_', '-')}.json"
        )
    samples = ["--samples", str(args.samples)] if args.samples else []
    for protocol in ("gt", "random"):
        for key, row in rows:
            dest = out / "eval" / f"{key}-{protocol}.json"
            if not dest.exists():
                scemos("eval", "generation", "--run", out / row.folder, "--evaluator", out / "evaluator", "--heading",
                       protocol, "--seed", args.seed, "--name", row.name, *samples,
                       *(["--refine-mode", row.refine] if row.refine else ["--no-refine"]), "--out", dest,
                       "--no-progress")  # fmt: skip
            shutil.copyfile(dest, args.results / dest.name)
        # the ceiling of ours without its planner: the tokenizer's codes of the true windows, decoded the same way
        # (from true headings only: the true tokens describe the motion relative to the true heading)
        dest = out / "eval" / f"oracle-{protocol}.json"
        if protocol == "gt" and not dest.exists():
            scemos("eval", "generation", "--run", out / "ours", "--evaluator", out / "evaluator", "--heading", protocol,
                   "--seed", args.seed, "--name", "ours with true tokens", "--oracle-tokens", *samples, "--out", dest,
                   "--no-progress")  # fmt: skip
        if dest.exists():
            shutil.copyfile(dest, args.results / dest.name)
    log(f"done; tables: python experiments/generation/make_tables.py --results {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
