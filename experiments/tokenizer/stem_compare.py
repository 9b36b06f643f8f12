"""The scene encoder's stem: the first design ("conv", 3x3 convolutions from the full 32 x 32 resolution) against
the patch stem ("patch", 4 x 4 patches embedded by a dense layer), same seeds, same world, `:cpu` size.

    python experiments/tokenizer/stem_compare.py --world WORLD [--runs runs/stems] [--seeds 0,1]   # train + eval
    python experiments/tokenizer/stem_compare.py --table [--readme]   # the table only [written into README.md]

Each variant is ``experiments/tokenizer/ours.py:cpu`` (1,000 steps) with the overrides of ``VARIANTS``; a
finished run or evaluation is skipped, an interrupted one resumes. The test-split metrics (all windows and the
interaction windows: sitting down, seated, standing up, stepping) are copied to
``experiments/tokenizer/results/stem-<variant>-s<seed>.json``, and ``--table`` prints the markdown table of
their means over seeds from those committed files (``--readme``: also into experiments/tokenizer/README.md,
between ``<!-- stems:start -->`` and ``<!-- stems:end -->``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "tokenizer" / "results"
VARIANTS = {
    "conv": ["--config.model.scene_stem=conv"],
    "patch": ["--config.model.scene_stem=patch"],
    "patch16": ["--config.model.scene_stem=patch", "--config.model.scene_channels=16"],
}
COLUMNS = (("mpjpe_mm", "MPJPE mm"), ("root_height_error_mm", "root height err mm"), ("contact", "contact"),
           ("penetration_mean_mm", "penetration mm"))  # fmt: skip


def run(world: Path, runs: Path, variant: str, seed: int) -> Path:
    scemos = [sys.executable, "-m", "scemos_jax.cli"]
    workdir = runs / f"{variant}_s{seed}"
    if not (workdir / "eval_test.json").exists():
        subprocess.run([*scemos, "train", "tokenizer", "--config", str(ROOT / "experiments/tokenizer/ours.py:cpu"),
                        "--workdir", str(workdir), f"--config.data.path={world}", f"--config.train.seed={seed}",
                        "--no-progress", *VARIANTS[variant]], check=True)  # fmt: skip
        subprocess.run([*scemos, "eval", "tokenizer", "--workdir", str(workdir), "--split", "test", "--no-progress"],
                       check=True)  # fmt: skip
    return workdir / "eval_test.json"


def collect(eval_json: Path, variant: str, seed: int) -> None:
    rec = json.loads(eval_json.read_text())
    out = {"variant": variant, "seed": seed, "overrides": VARIANTS[variant], "steps": rec.get("step"),
           "all": rec["metrics"], "interaction": rec.get("breakdown", {}).get("interaction")}  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"stem-{variant}-s{seed}.json").write_text(json.dumps(out, indent=1) + "\n")


def table(results: Path = RESULTS) -> str:
    rows = {}
    for p in sorted(results.glob("stem-*.json")):
        r = json.loads(p.read_text())
        rows.setdefault(r["variant"], []).append(r)
    head = "| stem | seeds | " + " | ".join(f"{n} (all / interaction)" for _, n in COLUMNS) + " |"
    lines = [head, "|---|---|" + "---|" * len(COLUMNS)]
    for variant in VARIANTS:
        rs = rows.get(variant)
        if not rs:
            continue

        def mean(group, key, rs=rs):
            vals = [r[group][key] for r in rs if r.get(group)]
            return sum(vals) / len(vals)

        fmt = {"contact": ".3f"}
        cells = [f"{mean('all', k):{fmt.get(k, '.1f')}} / {mean('interaction', k):{fmt.get(k, '.1f')}}"
                 for k, _ in COLUMNS]  # fmt: skip
        lines.append(f"| {variant} | {','.join(str(r['seed']) for r in rs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", type=Path, help="a prepared dataset folder (scemos data synth + prepare)")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "stems")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--table", action="store_true", help="only print the table of the committed results")
    ap.add_argument("--readme", action="store_true", help="also write the table into experiments/tokenizer/README.md")
    args = ap.parse_args(argv)
    if not args.table:
        if args.world is None:
            ap.error("--world is required to train (or pass --table)")
        for variant in args.variants.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                collect(run(args.world.resolve(), args.runs, variant, seed), variant, seed)
    text = table()
    print(text)
    if args.readme:
        if str(ROOT) not in sys.path:
            sys.path.insert(0, str(ROOT))
        from experiments.tokenizer.table2 import write_readme

        write_readme(text, block="stems")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
