"""The Table 1 pipeline at CPU size: one world, the run folders of every row, the evaluator and the evaluations.

    python experiments/generation/pipeline.py --out runs/table1 [--scenes 16] [--seed 0] [--steps-scale 1.0]
        [--only world,prepare,ours,a5,a6,evaluator,eval]

Every step resumes (a finished step is skipped, an interrupted training run continues from its checkpoint), so
re-running the same command finishes the job. Layout under ``--out``::

    world/                     the synthetic world (scemos data synth), prepared (rasters, views, texts)
    ours/{tokenizer,planner,refiner}/      ours: scene-aware tokenizer, DINOv2-slot image features
    a5/{tokenizer,planner,refiner}/        A5: the planner over the scene-agnostic (A1) tokenizer
    a6/{tokenizer,planner,refiner}/        A6: the planner on EfficientNet-Lite0 (ImageNet) view features
    evaluator/                             the text-motion evaluator (scemos train evaluator)
    eval/<row>-<protocol>.json             scemos eval generation outputs (committed copies: results/)

The rows share what they do not ablate: a5 and a6 take ours' refiner (a copy), a6 ours' tokenizer (a link).
A7 is ours evaluated with ``--no-refine``. The commands each step runs are printed, so any step can be re-run by
hand.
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
EXP = ROOT / "experiments"
STEPS = ("world", "prepare", "ours", "a5", "a6", "evaluator", "eval")


def log(msg: str) -> None:
    print(f"[table1 {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def scemos(*args: str) -> None:
    cmd = [sys.executable, "-m", "scemos_jax.cli", *map(str, args)]
    log("$ scemos " + " ".join(map(str, args)))
    subprocess.run(cmd, check=True)


def trained(workdir: Path, steps: int) -> bool:
    ck = workdir / "checkpoints"
    return ck.is_dir() and any(p.name.isdigit() and int(p.name) >= steps for p in ck.iterdir())


def train(stage: str, config: str, workdir: Path, steps: int, *overrides: str) -> None:
    if trained(workdir, steps):
        log(f"{workdir} is trained to step {steps}")
        return
    scemos("train", stage, "--config", config, "--workdir", workdir, f"--config.train.steps={steps}", *overrides,
           "--no-progress")  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/table1"))
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--sequences-per-scene", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tokenizer-steps", type=int, default=1000)
    p.add_argument("--planner-steps", type=int, default=600)
    p.add_argument("--refiner-steps", type=int, default=600)
    p.add_argument("--evaluator-steps", type=int, default=1500)
    p.add_argument("--samples", type=int, default=0, help="eval: test annotations (0 = all)")
    p.add_argument("--only", default=",".join(STEPS), help=f"comma-separated steps of {STEPS}")
    args = p.parse_args(argv)
    only = set(args.only.split(","))
    out = args.out.resolve()
    world = out / "world"
    out.mkdir(parents=True, exist_ok=True)

    if "world" in only and not (world / "dataset.json").exists():
        scemos("data", "synth", "--out", world, "--scenes", args.scenes, "--sequences-per-scene",
               args.sequences_per_scene, "--seed", args.seed)  # fmt: skip
    from scemos_jax.features.encoders import make_image_encoder

    builtin_id = make_image_encoder(None).id
    if "prepare" in only:
        scemos("data", "prepare", world)
    d = f"--config.data.path={world}"
    feats = f"--config.features.image_encoder={builtin_id}"
    if "ours" in only:
        train("tokenizer", f"{EXP}/tokenizer/ours.py:cpu", out / "ours/tokenizer", args.tokenizer_steps, d)
        train("planner", f"{EXP}/planner/default.py:demo", out / "ours/planner", args.planner_steps, feats)
        train("refiner", f"{EXP}/refiner/default.py:demo", out / "ours/refiner", args.refiner_steps)
    if "a5" in only:
        train("tokenizer", f"{EXP}/tokenizer/a1_no_scene.py:cpu", out / "a5/tokenizer", args.tokenizer_steps, d)
        train("planner", f"{EXP}/planner/default.py:demo", out / "a5/planner", args.planner_steps, feats)
        if not (out / "a5/refiner").exists():
            shutil.copytree(out / "ours/refiner", out / "a5/refiner")
    if "a6" in only:
        scemos("data", "prepare", world, "--image-encoder", "efficientnet-lite0")
        (out / "a6").mkdir(exist_ok=True)
        if not (out / "a6/tokenizer").exists():
            os.symlink("../ours/tokenizer", out / "a6/tokenizer")
        a6_id = make_image_encoder("efficientnet-lite0").id
        train("planner", f"{EXP}/planner/default.py:demo", out / "a6/planner", args.planner_steps,
              f"--config.features.image_encoder={a6_id}")  # fmt: skip
        if not (out / "a6/refiner").exists():
            shutil.copytree(out / "ours/refiner", out / "a6/refiner")
    if "evaluator" in only:
        train("evaluator", f"{EXP}/evaluator/default.py:cpu", out / "evaluator", args.evaluator_steps, d)
        if not (out / "evaluator/eval_test.json").exists():
            scemos("eval", "evaluator", "--workdir", out / "evaluator", "--split", "test")
    if "eval" in only:
        samples = ["--samples", str(args.samples)] if args.samples else []
        rows = [("ours", "ours", ()), ("a5", "a5", ()), ("a6", "a6", ()), ("a7", "ours", ("--no-refine",))]
        for protocol in ("gt", "random"):
            for name, run, extra in rows:
                dest = out / "eval" / f"{name}-{protocol}.json"
                if dest.exists() or not (out / run / "planner").exists():
                    continue
                scemos("eval", "generation", "--run", out / run, "--evaluator", out / "evaluator", "--heading",
                       protocol, "--seed", args.seed, "--name", name, *samples, *extra, "--out", dest)  # fmt: skip
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
