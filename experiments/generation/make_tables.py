"""Regenerates the Table 1 / Table A.2 markdown tables from the committed eval JSONs (never typed by hand).

    python experiments/generation/make_tables.py [--results experiments/generation/results] [--check]

Reads ``<row>-<gt|random>.json`` (scemos eval generation), ``evaluator-test.json`` (scemos eval evaluator),
``tokenizer-<row>-test[-refined].json`` (scemos eval tokenizer [--refiner]), ``curve-*.json`` (curves.py) and
``teacher-forced-*.json`` (teacher_forced.py), ``sweep-*.json`` (evaluations at other guidance scales)
``recipe-cpu[-goal|-goal4]-<gt|random>.json`` (``scemos demo --size cpu --goal-weight 0|1|4``) and
``recipe-cpu-ground[-oracle-goal]-<gt|random>.json`` (the CPU recipe's planner with the view goal head, grounding
examples and the goal fed to the decoder; ``--oracle-goal``: told the true goal), ``recipe-cpu-oracle-tokens-gt.json``
(``--oracle-tokens`` on the recipe's world), and
rewrites the block between ``<!-- tables:start -->`` and ``<!-- tables:end -->`` of
experiments/generation/README.md. ``--check`` exits 1
when the README's block is not what the results give.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
from experiments.generation.pipeline import ROWS as PIPELINE_ROWS  # noqa: E402

ROWS = (*PIPELINE_ROWS, "oracle")  # the pipeline's rows, then its true-token ceiling
START, END = "<!-- tables:start -->", "<!-- tables:end -->"
# the CPU recipe's evaluations: (row label, file stem of <stem>-<gt|random>.json)
RECIPES = (
    ("recipe (goal weight 0)", "recipe-cpu"),
    ("recipe + goal head (weight 1)", "recipe-cpu-goal"),
    ("recipe + goal head (weight 4)", "recipe-cpu-goal4"),
    ("recipe + view goal head, grounding examples, goal fed", "recipe-cpu-ground"),
    ("the same, told the true goal (diagnostic)", "recipe-cpu-ground-oracle-goal"),
    ("the same, always the true goal in training (goal_teacher_prob 1)", "recipe-cpu-ground-t1"),
    ("that one told the true goal (diagnostic)", "recipe-cpu-ground-t1-oracle-goal"),
    ("decoding the true tokens (the tokenizer's ceiling)", "recipe-cpu-oracle-tokens"),
)


def _load(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def tables(results: Path) -> str:
    from scemos_jax.evaluation.generation_eval import markdown_header, markdown_row

    out = []
    ev = _load(results / "evaluator-test.json")
    if ev:
        rp = ev["metrics"]["r_precision"]
        out.append(
            f"Evaluator (`scemos eval evaluator`, step {ev['step']}) on the real test motions ({ev['num_segments']} "
            f"annotated segments, {ev['distinct_texts']} distinct texts): R-precision top-1 "
            f"{rp['top1']['mean']:.3f} ± {rp['top1']['conf95']:.3f}, top-2 {rp['top2']['mean']:.3f}, top-3 "
            f"{rp['top3']['mean']:.3f} (pools of {rp['pool_size']['mean']:.0f}; chance 1/32), MM-Dist "
            f"{ev['metrics']['mm_dist']:.3f}, diversity {ev['metrics']['diversity']['mean']:.3f}, FID between two "
            f"halves of the real test motions {ev['fid_half_split']:.3f}: the ceiling of the rows below."
        )
        out.append("")
    for protocol, title in (("gt", "ground-truth start headings"), ("random", "random start headings")):
        recs = [(r, _load(results / f"{r}-{protocol}.json")) for r in ROWS]
        recs = [(r, x) for r, x in recs if x]
        if not recs:
            continue
        first = recs[0][1]
        out.append(f"**Table 1 + A.2, {title}** ({first['num_samples']} test annotations in unseen rooms, seed "
                   f"{first['seed']}, guidance {first['guidance']}):")  # fmt: skip
        out.append("")
        out.append(markdown_header())
        out.append(markdown_row("ground truth", protocol, first["ground_truth"]))
        for _, rec in recs:
            out.append(markdown_row(rec["name"], protocol, rec["metrics"]))
        out.append("")
        steps = ", ".join(f"{rec['name']}: planner step {rec['planner_step']}" for _, rec in recs)
        m0 = first["metrics"]
        out.append(f"Goal accuracy counts the {m0['goal_samples']} annotations that start more than 0.5 m from their "
                   f"goal; {m0['goal_at_start']:.3f} of all start within reach (sit down, stand up, stay seated). "
                   f"{steps}.")  # fmt: skip
        out.append("")
    tok = [(label, _load(results / f"tokenizer-ours-test{suffix}.json"))
           for label, suffix in (("ours, refiner: ground-plane motion (default)", "-refined-xz"),
                                 ("ours, refiner: whole root", "-refined"), ("A7: no refiner", ""))]  # fmt: skip
    if all(r for _, r in tok):
        from scemos_jax.evaluation.tokenizer_eval import MARKDOWN_HEADER

        out.append("**Table 2, A7**: the tokenizer's reconstruction of the test windows with and without the "
                   "refiner's root trajectory (`scemos eval tokenizer [--refiner]`):")  # fmt: skip
        out.append("")
        out.append(MARKDOWN_HEADER)
        for label, r in tok:
            m = r["metrics"]
            out.append(f"| {label} | {m['mpjpe_mm']:.2f} | {m['mpjve_mm']:.2f} | {m['contact']:.3f} | "
                       f"{m['penetration_mean_mm']:.2f} | {m['penetration_max_mm']:.1f} | {m['codebook_usage']:.3f} | "
                       f"{r['step']} |")  # fmt: skip
        out.append("")
    recipes = [(label, [(h, _load(results / f"{stem}-{h}.json")) for h in ("gt", "random")])
               for label, stem in RECIPES]  # fmt: skip
    recipes = [(label, recs) for label, recs in recipes if any(r for _, r in recs)]
    if recipes:
        r0 = next(r for _, recs in recipes for _, r in recs if r)
        steps = ", ".join(f"{label}: planner step {next(r for _, r in recs if r)['planner_step']}"
                          for label, recs in recipes)  # fmt: skip
        out.append(f"**The CPU recipe** (`scemos demo --size cpu [--goal-weight W]`: its own 24-room world, DINOv2 "
                   f"ViT-S/14 features of the ego view; {steps}; {r0['num_samples']} test annotations, "
                   f"{r0['metrics']['goal_samples']} of which must move to their goal):")  # fmt: skip
        out.append("")
        out.append(markdown_header())
        for i, h in enumerate(("gt", "random")):
            out.append(markdown_row("ground truth", h, r0["ground_truth"]))
            for label, recs in recipes:
                if recs[i][1]:
                    out.append(markdown_row(label, h, recs[i][1]["metrics"]))
        out.append("")
        head = [(label, h, r) for label, recs in recipes for h, r in recs
                if r and r["metrics"].get("goal_head_error_m") is not None and not r.get("oracle_goal")
                and not r.get("oracle_tokens")]  # fmt: skip
        if head:
            out.append("**The view goal head at generation** (m; where it puts the target at the first segment's "
                       "start against the target's footprint centre, test annotations with a target):")  # fmt: skip
            out.append("")
            out.append("| row | starts | goal head error (m) |")
            out.append("|---|---|---|")
            out += [f"| {label} | {h} | {r['metrics']['goal_head_error_m']:.2f} |" for label, h, r in head]
            out.append("")
    tf = [_load(p) for p in sorted(results.glob("teacher-forced-*.json"))]
    if tf:
        out.append("**Teacher-forced next-token accuracy** of the planner (`teacher_forced.py`; train rooms against "
                   "unseen val/test rooms):")  # fmt: skip
        out.append("")
        out.append("| planner | step | train | val | test | train windows |")
        out.append("|---|---|---|---|---|---|")
        for r in tf:
            acc = {k: v["accuracy"] for k, v in r["splits"].items()}
            out.append(f"| {r['label']} | {r['planner_step']} | {acc['train']:.3f} | {acc['val']:.3f} | "
                       f"{acc['test']:.3f} | {r['splits']['train']['windows']} |")  # fmt: skip
        out.append("")
        goal = [r for r in tf if "goal_error_m" in r["splits"]["train"]]
        if goal:
            out.append("**The goal head's error** (m; mean distance between the predicted and the true body-frame "
                       "position of the target at the window start, teacher-forced windows with a target), against "
                       "always predicting the training windows' mean goal:")  # fmt: skip
            out.append("")
            out.append("| planner | step | train | val | test |")
            out.append("|---|---|---|---|---|")
            for r in goal:
                sp = r["splits"]
                cells = [f"{sp[k]['goal_error_m']:.2f} (constant {sp[k]['goal_error_constant_m']:.2f})"
                         for k in ("train", "val", "test")]  # fmt: skip
                out.append(f"| {r['label']} | {r['planner_step']} | " + " | ".join(cells) + " |")
            out.append("")
    sweep = sorted((_load(p) for p in results.glob("sweep-*.json")), key=lambda r: (r["name"], r["guidance"]))
    if sweep:
        out.append("**Guidance scale** (`scemos eval generation --guidance S`, greedy decoding):")
        out.append("")
        out.append("| row | starts | guidance | goal acc. | dir. cos | violations | R@1 | FID |")
        out.append("|---|---|---|---|---|---|---|---|")
        for r in sweep:
            m = r["metrics"]
            out.append(f"| {r['name']} | {r['heading']} | {r['guidance']:g} | {m['goal_accuracy']:.3f} | "
                       f"{m['direction_cosine']:.2f} | {m['scene_violations']:.3f} | "
                       f"{m['r_precision']['top1']['mean']:.3f} | {m['fid']:.3f} |")  # fmt: skip
        out.append("")
    curves = [_load(p) for p in sorted(results.glob("curve-*.json"))]
    if curves:
        out.append("**Curves** (`curves.py`: one planner run's checkpoints, test split):")
        out.append("")
        out.append("| run | world | starts | planner step | goal acc. | goal acc. (object) | dir. cos | violations "
                   "| R@1 |")  # fmt: skip
        out.append("|---|---|---|---|---|---|---|---|---|")
        for c in curves:
            for p in c["points"]:
                cells = [p.get(k) for k in ("goal_accuracy", "goal_accuracy_object", "direction_cosine",
                                            "scene_violations", "r_precision_top1")]  # fmt: skip
                out.append(f"| {c['label']} | {Path(c['dataset']).parent.name} | {c['heading']} | {p['step']} | "
                           + " | ".join("-" if v is None else f"{v:.3f}" for v in cells) + " |")  # fmt: skip
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=HERE / "results")
    p.add_argument("--readme", type=Path, default=HERE / "README.md")
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    text = args.readme.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{args.readme}: no {START} ... {END} block to fill")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{START}\n{tables(args.results)}{END}{tail}"
    if args.check:
        return 0 if new == text else 1
    args.readme.write_text(new)
    print(tables(args.results), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
