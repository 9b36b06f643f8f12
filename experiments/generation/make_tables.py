"""Regenerates the Table 1 / Table A.2 markdown tables from the committed eval JSONs (never typed by hand).

    python experiments/generation/make_tables.py [--results experiments/generation/results] [--check]

Reads ``<row>-<gt|random>.json`` (scemos eval generation), ``evaluator-test.json`` (scemos eval evaluator),
``tokenizer-<row>-test[-refined].json`` (scemos eval tokenizer [--refiner]), ``curve-*.json`` (curves.py) and
``teacher-forced-*.json`` (teacher_forced.py), ``sweep-*.json`` (evaluations at other guidance scales),
``goal-readouts-*.json`` (goal_readouts.py), ``goal-views-*.json`` (goal_views.py), ``goal-sweep-*.json``
(goal_sweep.py), ``recipe-cpu[-goal|-goal4]-<gt|random>.json`` (``scemos demo --size cpu-goal --goal-weight 0|1|4``),
``recipe-cpu-every*`` (the planner's goal in every token, token corruption, the best of N plans; the last is
``scemos demo --size cpu``) and
``recipe-cpu-ground[-oracle-goal]-<gt|random>.json`` (the CPU recipe's planner with the view goal head, grounding
examples and the goal fed to the decoder; ``--oracle-goal``: told the true goal), ``recipe-cpu-oracle-tokens-gt.json``
(``--oracle-tokens`` on the recipe's world), and
rewrites the block between ``<!-- tables:start -->`` and ``<!-- tables:end -->`` of
experiments/generation/README.md, and the short summary between ``<!-- generation-summary:start -->`` and
``<!-- generation-summary:end -->`` and the whole-demo table between ``<!-- demo-runs:start -->`` and
``<!-- demo-runs:end -->`` of the top-level README.md (from ``demo-*.json``: a ``scemos demo`` run's
report.json). ``--check`` exits 1 when a block is not what the
results give.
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
SEED0_ROW = "recipe-cpu-every-c5-best8"  # the CPU recipe's seed-0 row as `scemos demo --size cpu --seed 1` ran
# the CPU recipe's evaluations: (row label, file stem of <stem>-<gt|random>.json)
RECIPES = (
    ("recipe (goal weight 0)", "recipe-cpu"),
    ("recipe + goal head (weight 1)", "recipe-cpu-goal"),
    ("recipe + goal head (weight 4)", "recipe-cpu-goal4"),
    ("recipe + view goal head, grounding examples, goal fed", "recipe-cpu-ground"),
    ("the same, told the true goal (diagnostic)", "recipe-cpu-ground-oracle-goal"),
    ("the same, always the true goal in training (goal_teacher_prob 1)", "recipe-cpu-ground-t1"),
    ("that one told the true goal (diagnostic)", "recipe-cpu-ground-t1-oracle-goal"),
    ("goal fed to every token too (goal_every_token), true goals in training", "recipe-cpu-every"),
    ("that one told the true goal (diagnostic)", "recipe-cpu-every-oracle-goal"),
    ("+ token corruption (token_keep_prob 0.5)", "recipe-cpu-every-c5"),
    ("that one told the true goal (diagnostic)", "recipe-cpu-every-c5-oracle-goal"),
    ("+ the best of 8 plans per segment by scene violations", SEED0_ROW),
    ("+ up to 32 plans while the best still violates (`--max-candidates 32`): the CPU recipe (`--size cpu`)",
     "recipe-cpu-every-c5-best8-max32"),
    ("the CPU recipe's planner trained 3000 steps instead of 2000 (greedy)", "recipe-cpu-every-c5-3k"),
    ("the 3000-step planner, the best of 8 plans by scene violations", "recipe-cpu-every-c5-3k-best8"),
    ("the same, the best of 8 by violations and the goal head's target (`--select goal`)",
     "recipe-cpu-every-c5-best8goal"),
    ("the goal_teacher_prob 1 row, the best of 8 by violations and its goal head's target",
     "recipe-cpu-ground-t1-best8goal"),
    ("decoding the true tokens (the tokenizer's ceiling)", "recipe-cpu-oracle-tokens"),
)
# the CPU recipe on a larger world: its `scemos demo` report (demo-<BIG_WORLD>.json's evaluations head the table)
# and the rows evaluated on that run, (row label, file stem)
BIG_WORLD = "demo-cpu-rooms60"
DEFAULT_RUN = "demo-cpu-rooms60-distinct"  # `scemos demo --size cpu` as it is now (texts that name one object)
ANY_BOX = ("the same run, its plans' goal allowed into any box near the goal head's point, not only one the prompt "
           "names (`GOAL_BOXES` before)")  # fmt: skip
ONE_VIEW = ("the same run, its goal head reading the planner's view alone (`--goal-views 1`, before), not 8 views "
            "turned by 45 degrees at a time")  # fmt: skip
DEFAULT_RUN_ROWS = (
    (ONE_VIEW, "recipe60d-v1"),
    (ANY_BOX, "recipe60d-any"),
    ("that one with its plans' goal term measured from the goal head's point instead of its object's footprint "
     "(`GOAL_DISTANCE` before)", "recipe60d-point"),
)
# the same recipe on other seeds (each its own world, cues and stages: `scemos demo --size cpu --seed S`)
DEFAULT_RUN_SEEDS = (
    ("demo-cpu-rooms60-distinct-seed1", ((ONE_VIEW, "recipe60d-s1-v1"), (ANY_BOX, "recipe60d-s1-any"))),
)
# the CPU recipe run again from nothing on one machine, and Table 1's rows at its scale on that run
# (recipe_rows.py: the run with one stage swapped, scored by its evaluator)
RERUN = "demo-cpu-rooms60-distinct-rerun"
RERUN_ROWS = (("A5: its planner over the scene-agnostic tokenizer (A1; recipe_rows.py --row a5)",
               "demo-cpu-rooms60-distinct-a5"),
              ("A6: the recipe on EfficientNet-Lite0 view features (recipe_rows.py --row a6)",
               "demo-cpu-rooms60-distinct-a6"))  # fmt: skip
BIG_WORLD_ORACLE = "recipe60-oracle-tokens"  # its true tokens decoded (`scemos eval generation --oracle-tokens`)
BIG_WORLD_ROWS = (
    ("the same, up to 64 plans per segment instead of 32", "recipe60-m64"),
    ("the same run before the goal read-out and the candidates' temperature: the goal head's attention-weighted "
     "mean, candidates at temperature 1", "recipe60-mean-t1"),
    ("the recipe before the 16 x 16 grid: its goal head on the 7 x 7 patches (`image_encoder=None`, "
     "`demo-cpu-rooms60-g7.json`)", "recipe60-g7"),
    ("that 7 x 7 run before `scemos tune goal-head`: its planner's own goal head, the best of 8 up to 32 by "
     "violations (`--select scene`)", "recipe60-scene"),
    ("the same, the best of 8 up to 32 by violations and the goal head's target (`--select goal`)",
     "recipe60-select-goal"),
    ("its 7 x 7 goal head trained alone on 720 grounding rooms only (no motion windows), `--select goal`",
     "recipe60-tuned-select-goal"),
    ("its 7 x 7 goal head trained alone on 720 grounding rooms (other seed) and the training windows, "
     "`--select goal`", "recipe60-tunedw-select-goal"),
    ("the same on 1200 grounding rooms (240 + 480 + 480 of seeds 0, 2, 3), `--select goal`",
     "recipe60-tuned1200-select-goal"),
    ("the 7 x 7 run's planner told the true goal, `--select goal` (diagnostic: the decoder's ceiling)",
     "recipe60-oracle-goal-select-goal"),
    ("decoding the true tokens (the tokenizer's ceiling)", BIG_WORLD_ORACLE),
)
BIG_WORLD_SUMMARY = ("recipe60-g7", "recipe60-scene")  # its rows the README's summary shows too
# the README's summary: (label, metric key, how it is read, better) over the recipe rows that are not diagnostics
SUMMARY = (
    ("R-precision top-1 (pools of 32)", "r1", ">= 0.5", max),
    ("goal accuracy (annotations that must move)", "goal_accuracy", ">= 0.6", max),
    ("scene violations (fraction of frames)", "scene_violations", "<= 0.01", min),
    ("direction cosine (walks)", "direction_cosine", "", max),
)
SUMMARY_START, SUMMARY_END = "<!-- generation-summary:start -->", "<!-- generation-summary:end -->"
DEMO_START, DEMO_END = "<!-- demo-runs:start -->", "<!-- demo-runs:end -->"
# DemoConfig fields whose default differs from what ran before they existed
BEFORE_FIELDS = {"goal_readout": "mean", "distinct_texts": False, "goal_views": 1}


def _goal_rule(settings: dict) -> str:
    """How a sweep's plans were scored on their goal (records from before the fields: point, any box)."""
    return f"{settings.get('goal_distance', 'point')}, {settings.get('goal_boxes', 'any')}"


def _head_table(records: list, count_head: str, columns: list, count, cells) -> list[str]:
    """Markdown lines of a goal-head read-out table (goal_readouts.py, goal_views.py): a row per record, its run,
    split, start headings, ``count(record)`` and ``cells(record)`` under ``columns``; a blank line before and after."""
    lines = ["", f"| run | split | starts | {count_head} | " + " | ".join(columns) + " |",
             "|---|---|---|---|" + "---|" * len(columns)]  # fmt: skip
    for r in records:
        lines.append(f"| {Path(r['run']).parent.name} | {r['split']} | {r['heading']} | {count(r)} | "
                     + " | ".join(cells(r)) + " |")  # fmt: skip
    return lines + [""]


def _load(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def _evals(results: Path, stem: str) -> dict:
    """A row's evaluations from true and random headings, ``{"gt": record or None, "random": ...}``."""
    return {h: _load(results / f"{stem}-{h}.json") for h in ("gt", "random")}


def _report_evals(report: dict) -> list:
    """A `scemos demo` report's evaluations as a recipe row's [(heading, eval record)]."""
    return [(h, report["evaluation"][h]) for h in ("gt", "random")]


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
    recipes = [(label, list(_evals(results, stem).items())) for label, stem in RECIPES]
    out += _recipe_block(recipes, "`scemos demo --size cpu-goal [--goal-weight W]`, `--size cpu-ground`, "
                         "`--size cpu`: their own 24-room world")  # fmt: skip
    # the CPU recipe as it is, then the 60-room run before distinct texts: each demo run's evaluations, then the rows
    # evaluated on its run
    distinct = ", texts that name one object"
    for stem, more, world in ((DEFAULT_RUN, DEFAULT_RUN_ROWS, distinct),
                              *((s, rows, distinct) for s, rows in DEFAULT_RUN_SEEDS),
                              (BIG_WORLD, BIG_WORLD_ROWS, "")):  # fmt: skip
        run = _load(results / f"{stem}.json")
        if run:
            command = demo_command(run["config"])
            rows = [(f"the CPU recipe ({command})", _report_evals(run))]
            rows += [(label, list(_evals(results, s).items())) for label, s in more]
            out += _recipe_block(rows, f"{command}: its own {run['config']['num_scenes']}-room world{world}")
    run = _load(results / f"{RERUN}.json")
    if run:
        command = demo_command(run["config"])
        rows = [(f"the CPU recipe ({command}, run again from nothing)", _report_evals(run))]
        rows += [(label, _report_evals(r))
                 for label, r in ((label, _load(results / f"{stem}.json")) for label, stem in RERUN_ROWS) if r]
        out += _recipe_block(rows, f"{command} run again, and Table 1's rows at its scale on that run: its own "
                                   f"{run['config']['num_scenes']}-room world, texts that name one object, one "
                                   "evaluator")  # fmt: skip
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
    tuned = [(p.stem.removeprefix("goal-tune-"), _load(p)) for p in sorted(results.glob("goal-tune-*.json"))]
    if tuned:
        out.append("**The goal head trained alone** (`scemos tune goal-head`, its `goal_tune.json`; mean error in m "
                   "before -> after, and the fraction within 0.5 m; held out: the last 10 % of the grounding rooms "
                   "and the planner's val windows; a run without windows trained on grounding examples "
                   "alone):")  # fmt: skip
        out.append("")
        out.append("| run | grounding rooms (trained / held out) | steps (best) | held-out grounding rooms "
                   "| within 0.5 m | val windows | within 0.5 m | seconds |")  # fmt: skip
        out.append("|---|---|---|---|---|---|---|---|")
        for name, r in tuned:
            def cells(key, r=r):  # records written before the windows were added hold the grounding error alone
                b, a = (r[k].get(key, r[k] if key == "grounding" else None) for k in ("before", "after"))
                if not b:
                    return "-", "-"
                return (f"{b['mean_m']:.2f} -> {a['mean_m']:.2f}", f"{b['within_0.5m']:.2f} -> {a['within_0.5m']:.2f}")

            out.append(f"| {name} | {r['rooms']['train']} / {r['rooms']['held_out']} | {r['config']['steps']} "
                       f"({r['best_step']}) | " + " | ".join([*cells("grounding"), *cells("windows")])
                       + f" | {r['seconds']:.0f} |")  # fmt: skip
        out.append("")
    readouts = [_load(p) for p in sorted(results.glob("goal-readouts-*.json"))]
    if readouts:
        out.append("**Reading the goal head's attention** (`goal_readouts.py`: at each annotation's start, the "
                   "fraction of the annotations with a target whose read-out lies within 0.5 m of the target's "
                   "centre, all / those that must move, and the mean error; the planner's own read-out is the "
                   "mean):")  # fmt: skip
        out += _head_table(readouts, "annotations (must move)", list(readouts[0]["readouts"]),
                           lambda r: f"{r['annotations']} ({r['moving']})",
                           lambda r: [f"{v['within_0.5m']:.3f} / {v['within_0.5m_moving']:.3f} ({v['mean_m']:.2f} m)"
                                      for v in r["readouts"].values()])  # fmt: skip
    views = [_load(p) for p in sorted(results.glob("goal-views-*.json"))]
    if views:
        out.append("**Reading the goal head from turned views** (`goal_views.py`: at the start of each annotation "
                   "that must move, the goal head reads K ego views turned by 360 / K degrees at a time and pools "
                   "them, as `scemos generate --goal-views K` does; the fraction whose pooled mode / mean lies within "
                   "0.5 m of the target's centre, and the mode's mean error):")  # fmt: skip
        out += _head_table(views, "must move", [f"{k} view" + "s" * (k != "1") for k in views[0]["views"]],
                           lambda r: r["moving"],
                           lambda r: [f"{v['mode']['within_0.5m']:.3f} / {v['mean']['within_0.5m']:.3f} "
                                      f"({v['mode']['mean_m']:.2f} m)" for v in r["views"].values()])  # fmt: skip
    goal_sweep = sorted((_load(p) for p in results.glob("goal-sweep-*.json")),
                        key=lambda r: (r["run"], r["split"] != "val", bool(r.get("all_annotations")), r["oracle_goal"],
                                       tuple(str(v) for k, v in r["settings"].items()
                                             if k not in ("goal_distance", "goal_boxes")),
                                       r["violation_weight_m"], _goal_rule(r["settings"])))  # fmt: skip
    if goal_sweep:
        out.append("**Generation settings** (`goal_sweep.py`: generated as `scemos eval generation --select goal` "
                   "does for the annotations that must move, or all; goal accuracy of those that must move, scene "
                   "violations of those generated; chosen on val):")  # fmt: skip
        out.append("")
        out.append("| run | split | starts | annotations | goal read-out | temperature | guidance | plans (up to) "
                   "| violation weight (m) | goal miss from, goal box | goal acc. | violations "
                   "| goal head within 0.5 m | seconds |")  # fmt: skip
        out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in goal_sweep:
            st = r["settings"]
            readout = "true goal (diagnostic)" if r["oracle_goal"] else st["goal_readout"]
            who = "all" if r.get("all_annotations") else "must move"
            out.append(f"| {Path(r['run']).parent.name} | {r['split']} | {r['heading']} | {who} | {readout} | "
                       f"{st['temperature']:g} | {st['guidance']:g} | {st['candidates']} ({st['max_candidates']}) | "
                       f"{r['violation_weight_m']:g} | {_goal_rule(st)} | "
                       f"{r['goal_accuracy']:.3f} ({r['reached']} / {r['samples']}) | "
                       f"{r['scene_violations']:.4f} | {r['head_within_0.5m']:.3f} | {r['seconds']:.0f} |")  # fmt: skip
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
    ambiguity = [_load(p) for p in sorted(results.glob("text-ambiguity-*.json"))]
    if ambiguity:
        out.append("**Texts that fit two objects** (`text_ambiguity.py`: annotations scored for goal accuracy whose "
                   "text another piece of furniture of the room fits too, same label and no colour, or the same "
                   "colour):")  # fmt: skip
        out.append("")
        splits = list(ambiguity[0]["splits"])
        out.append("| world | distinct_texts | " + " | ".join(splits) + " |")
        out.append("|---|---|" + "---|" * len(splits))
        for r in ambiguity:
            cells = [f"{v['ambiguous']} / {v['scored_with_target']}" for v in r["splits"].values()]
            out.append(f"| {r['world']} | {r['distinct_texts']} | " + " | ".join(cells) + " |")
        out.append("")
    bounds = [_load(p) for p in sorted(results.glob("r-precision-bound-*.json"))]
    if bounds:
        out.append("**What R-precision can reach from the motion alone** "
                   "(`experiments/evaluator/r_precision_bound.py`: the expected R@1 / R@3 of the Bayes-optimal "
                   "evaluator that knows of a motion only its class, pools of 32 as `scemos eval generation`; a "
                   "walk's target label is not in the motion, nor are colours and synonyms):")  # fmt: skip
        out.append("")
        readings = [k for k in bounds[0] if isinstance(bounds[0][k], dict) and "blind" in bounds[0][k]]
        out.append("| world | split | annotations (texts) | " + " | ".join(f"`{k}`" for k in readings) + " |")
        out.append("|---|---|---|" + "---|" * len(readings))
        for r in bounds:
            cells = [f"{r[k]['top1']['mean']:.3f} / {r[k]['top3']['mean']:.3f} ({r[k]['classes']}; blind "
                     f"{r[k]['blind']['top1']['mean']:.3f})" for k in readings]  # fmt: skip
            out.append(f"| {r['world']} | {r['split']} | {r['annotations']} ({r['distinct_texts']}) | "
                       + " | ".join(cells) + " |")  # fmt: skip
        out.append("")
        out.append("Each cell is R@1 / R@3 (classes; R@1 blind to how often each text of a class is said, the ceiling "
                   "of a contrastive evaluator that recognises the class). The readings: `kind_label` the kind of "
                   "action and the object's label (an upper bound), `kind_touch` the label only where the body "
                   "touches the object, `motion` also walks to furniture and to free spots one class and chairs, "
                   "sofas and stools one seat (what this world's motion shows), `kind` the kind alone, `text` every "
                   "text its own class (the check: 1).")  # fmt: skip
        out.append("")
        for r in bounds:
            if r.get("evaluator"):
                e = r["evaluator"]
                near = ", ".join(f"`{k}` {v:.3f}" for k, v in e["nearest_text_of_the_class"].items())
                out.append(f"On {r['world']}, the evaluator `{e['workdir']}` (step {e['step']}) scores R@1 "
                           f"{e['top1']:.3f} on the real motions; the text nearest to a motion is of its class: "
                           f"{near}.")  # fmt: skip
        out.append("")
    for r in (_load(p) for p in sorted(results.glob("evaluator-curve-*.json"))):
        out.append(f"**The evaluator's R-precision against its training steps** (`experiments/evaluator/curve.py`: "
                   f"{r['name']}, trained on `{r['dataset']}`; the real motions of each split against their "
                   f"texts):")  # fmt: skip
        out.append("")
        out.append("| step | val R@1 | val R@3 | test R@1 | test R@3 |")
        out.append("|---|---|---|---|---|")
        for q in r["points"]:
            out.append(f"| {q['step']} | {q['val']['top1']:.3f} | {q['val']['top3']:.3f} | {q['test']['top1']:.3f} | "
                       f"{q['test']['top3']:.3f} |")  # fmt: skip
        out.append("")
    demos = demo_runs(results)
    if demos:
        out.append("**Whole `scemos demo` runs** (one command each, world to evaluation; wall time and the evaluation "
                   "of its report.json, `demo-*.json`; each seed is its own world; the evaluations are of the "
                   "test split, from true / random start headings):")  # fmt: skip
        out += ["", demos]
    curves = [_load(p) for p in sorted(results.glob("curve-*.json"))]
    if curves:
        out.append("**Curves** (`curves.py`: one planner run's checkpoints, or planners trained on the first N "
                   "training rooms; test split):")  # fmt: skip
        out.append("")
        out.append("| run | world | starts | planner step | training rooms | goal acc. | goal acc. (object) | dir. cos "
                   "| violations | R@1 |")  # fmt: skip
        out.append("|---|---|---|---|---|---|---|---|---|---|")
        for c in curves:
            for p in c["points"]:
                cells = [p.get(k) for k in ("goal_accuracy", "goal_accuracy_object", "direction_cosine",
                                            "scene_violations", "r_precision_top1")]  # fmt: skip
                out.append(f"| {c['label']} | {Path(c['dataset']).parent.name} | {c['heading']} | {p['step']} | "
                           f"{p.get('rooms') or '-'} | "
                           + " | ".join("-" if v is None else f"{v:.3f}" for v in cells) + " |")  # fmt: skip
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def _recipe_block(recipes, world: str) -> list[str]:
    """The lines of one CPU-recipe table: ``recipes`` is [(row label, [(heading, eval record or None)])]."""
    from scemos_jax.evaluation.generation_eval import markdown_header, markdown_row

    out = []
    recipes = [(label, recs) for label, recs in recipes if any(r for _, r in recs)]
    if recipes:
        r0 = next(r for _, recs in recipes for _, r in recs if r)
        per = [(label, next(r for _, r in recs if r)["planner_step"]) for label, recs in recipes]
        steps = (f"planner step {per[0][1]} in every row" if len({st for _, st in per}) == 1
                 else ", ".join(f"{label}: planner step {st}" for label, st in per))  # fmt: skip
        out.append(f"**The CPU recipe** ({world}, DINOv2 ViT-S/14 features of the ego view; {steps}; "
                   f"{r0['num_samples']} test annotations, "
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
    return out


def demo_runs(results: Path) -> str:
    """The table of whole `scemos demo` runs (their report.json files, ``demo-*.json``), or ""."""
    demos = [_load(p) for p in sorted(results.glob("demo-*.json"))]
    if not demos:
        return ""
    out = ["| command | wall (min) | planner steps | test annotations (must move) | goal acc. | violations | dir. cos "
           "| R@1 | FID |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in demos:
        ev = [r["evaluation"][h]["metrics"] for h in ("gt", "random")]
        pair = lambda f, key, ev=ev: " / ".join(f.format(_value(m, key)) for m in ev)  # noqa: E731
        rec = r["evaluation"]["gt"]
        wall = sum(x["seconds"]["total"] for x in [*r.get("previous_runs", []), r]) / 60
        runs = len(r.get("previous_runs", [])) + 1
        wall = f"{wall:.1f}" + (f" ({runs} invocations)" if runs > 1 else "")
        if r.get("shared"):  # a recipe row (recipe_rows.py): the run's other stages are not in its time
            wall += f" ({', '.join(r['shared']['parts'])} of the run)"
        out.append(f"| {demo_command(r['config'])} | {wall} | {rec['planner_step']} | "
                   f"{rec['num_samples']} ({ev[0]['goal_samples']}) | {pair('{:.3f}', 'goal_accuracy')} | "
                   f"{pair('{:.3f}', 'scene_violations')} | {pair('{:.2f}', 'direction_cosine')} | "
                   f"{pair('{:.3f}', 'r1')} | {pair('{:.3f}', 'fid')} |")  # fmt: skip
    return "\n".join(out) + "\n"


def closest_size(config: dict) -> tuple[str, dict]:
    """The `scemos demo` size a report's config is closest to, and the fields (seed apart) that differ from it."""
    import dataclasses

    from scemos_jax.demo import SIZES, DemoConfig

    # a report written before a field existed ran as that field's default, or as BEFORE_FIELDS says where the
    # field's default is not what ran before it existed
    config = {**dataclasses.asdict(DemoConfig()), **BEFORE_FIELDS, **config}

    def diff(name):
        size = dataclasses.asdict(SIZES[name])
        return {k: v for k, v in config.items() if k != "seed" and size.get(k) != v
                and (k not in ("goal_readout", "goal_views") or config["goal_head"] == "view")}  # fmt: skip

    # the recipe's fields decide, not its world's size (--rooms), image encoder or generation settings (ties: the
    # size defined first)
    name = min(SIZES, key=lambda n: len(diff(n).keys() - {"num_scenes", "image_encoder", "temperature",
                                                          "goal_readout", "goal_views"}))  # fmt: skip
    return name, diff(name)


def demo_command(config: dict) -> str:
    """The `scemos demo` command of a report's config: its --size (and --seed), with the fields that differ."""
    name, diff = closest_size(config)
    seed = f" --seed {config['seed']}" if config.get("seed") else ""
    rooms = f" --rooms {diff.pop('num_scenes')}" if "num_scenes" in diff else ""
    extra = ", ".join(f"{k}={v}" for k, v in diff.items())
    return f"`scemos demo --size {name}{rooms}{seed}`" + (f" with {extra}" if extra else "")


def _value(m: dict, key: str):
    return m["r_precision"]["top1"]["mean"] if key == "r1" else m.get(key)


def summary(results: Path) -> str:
    """The top-level README's short table: the 16-room world's ground truth and ours row, and the best CPU recipe
    row per metric and protocol (diagnostic rows apart: told the true goal, decoding the true tokens)."""
    ours = _evals(results, "ours")
    recipes = [(label, h, _load(results / f"{stem}-{h}.json")) for label, stem in RECIPES for h in ("gt", "random")]
    recipes = [(label, h, r) for label, h, r in recipes if r]
    plain = [(label, h, r) for label, h, r in recipes if not r.get("oracle_goal") and not r.get("oracle_tokens")]
    told = [(h, r["metrics"]) for _, h, r in recipes if r.get("oracle_goal")]
    true_tokens = [(h, r["metrics"]) for _, h, r in recipes if r.get("oracle_tokens")]
    if not ours["gt"] or not plain:
        return ""
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    out = ["| what | ground truth | ours (16-room world, true / random headings) | best CPU recipe row, true headings "
           "| best CPU recipe row, random headings | target (issue 10) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for label, key, target, better in SUMMARY:
        cells = [fmt(_value(ours["gt"]["ground_truth"], key)),
                 " / ".join(fmt(_value(ours[h]["metrics"], key)) for h in ("gt", "random") if ours[h])]  # fmt: skip
        for h in ("gt", "random"):
            rows = [(_value(r["metrics"], key), name) for name, hh, r in plain if hh == h]
            rows = [x for x in rows if x[0] is not None]
            v, name = better(rows, key=lambda x: x[0]) if rows else (None, "")
            cells.append(f"{fmt(v)} ({name})" if rows else "-")
        out.append(f"| {label} | " + " | ".join(cells) + f" | {target} |")
    # the CPU recipe per seed: seed 0 is the recipe world's row, other seeds their whole `scemos demo --size cpu
    # --seed S` runs whose evaluations drew the same candidates as it
    seed0 = _evals(results, SEED0_ROW)
    runs = [(0, {h: r["metrics"] for h, r in seed0.items() if r})]
    drawn = lambda rec: (rec["candidates"], rec.get("max_candidates", rec["candidates"]))  # noqa: E731
    for r in (_load(path) for path in sorted(results.glob("demo-*.json"))):
        name, diff = closest_size(r["config"])
        same = seed0["gt"] and drawn(r["evaluation"]["gt"]) == drawn(seed0["gt"])
        # the recipe as seed 0's rows ran it: before the goal-head step, plans picked by scene violations
        before_tune = not r["config"].get("goal_tune_steps") and r["config"].get("select", "scene") == "scene"
        free = {"num_scenes", "candidates", "max_candidates", "goal_tune_steps", "goal_tune_rooms", "select",
                "image_encoder", "goal_readout", "temperature", "distinct_texts", "goal_views"}  # fmt: skip
        if r["config"]["seed"] and name == "cpu" and set(diff) <= free and before_tune and same:
            runs.append((r["config"]["seed"], {h: e["metrics"] for h, e in r["evaluation"].items()}))
    runs = [(seed, m) for seed, m in runs if len(m) == 2]
    if len(runs) > 1:
        cell = lambda h: ", ".join(f"{name} " + " / ".join(fmt(_value(m[h], key)) for _, m in runs)  # noqa: E731
                                   for name, key in (("goal", "goal_accuracy"), ("violations", "scene_violations")))
        seeds = " / ".join(str(seed) for seed, _ in runs)
        out.append(f"| the CPU recipe before its goal-head step, best of 8 plans by violations without extra "
                   f"rounds, seeds {seeds} (each its own 24-room world) "
                   f"| | | {cell('gt')} | {cell('random')} | |")  # fmt: skip
    metrics_cell = lambda m: ", ".join(f"{name} {fmt(_value(m, key))}" for name, key in  # noqa: E731
                               (("goal", "goal_accuracy"), ("violations", "scene_violations"), ("R@1", "r1")))
    # the CPU recipe as it is (per seed), then the run the rows below were measured on
    for stem in (DEFAULT_RUN, *(s for s, _ in DEFAULT_RUN_SEEDS), BIG_WORLD):
        r = _load(results / f"{stem}.json")
        if r:
            n, ev = r["config"]["num_scenes"], r["evaluation"]
            out.append(f"| the CPU recipe on a {n}-room world ({demo_command(r['config'])}; "
                       f"{ev['gt']['metrics']['goal_samples']} annotations must move) | | | "
                       f"{metrics_cell(ev['gt']['metrics'])} | {metrics_cell(ev['random']['metrics'])} "
                       "| |")  # fmt: skip
    big = _load(results / f"{BIG_WORLD}.json")
    if big:  # the rows evaluated on that run, and the true tokens decoded on it
        for label, stem in BIG_WORLD_ROWS:
            recs = _evals(results, stem)
            if stem in BIG_WORLD_SUMMARY and any(recs.values()):
                cells = " | ".join(metrics_cell(r["metrics"]) if r else "-" for r in recs.values())
                out.append(f"| {label} | | | {cells} | |")
        oracle = _evals(results, BIG_WORLD_ORACLE)["gt"]
        if oracle:
            out.append(f"| its true tokens decoded (the planner's ceiling on that world) | | | "
                       f"{metrics_cell(oracle['metrics'])} | | |")  # fmt: skip
    for label, recs in (("the planner told the true goal (`--oracle-goal`), 24-room world, range over rows", told),
                        ("decoding the true tokens, 24-room world (the planner's ceiling)", true_tokens)):  # fmt: skip
        if recs:
            def span(k, recs=recs):
                lo, hi = min(m[k] for _, m in recs), max(m[k] for _, m in recs)
                return f"{lo:.3f}" if lo == hi else f"{lo:.3f}-{hi:.3f}"

            heads = " and ".join(sorted({"true" if h == "gt" else "random" for h, _ in recs}, reverse=True))
            out.append(f"| {label} | | | goal {span('goal_accuracy')}, violations {span('scene_violations')}, "
                       f"direction {span('direction_cosine')} ({heads} headings) | | |")  # fmt: skip
    return "\n".join(out) + "\n"


def _fill(text: str, start: str, end: str, body: str, where: Path) -> str:
    if start not in text or end not in text:
        raise SystemExit(f"{where}: no {start} ... {end} block to fill")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{body}{end}{tail}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=HERE / "results")
    p.add_argument("--readme", type=Path, default=HERE / "README.md")
    p.add_argument("--check", action="store_true")
    p.add_argument("--top-readme", type=Path, default=ROOT / "README.md", help="gets the short summary table")
    args = p.parse_args(argv)
    stale = False
    for path, start, end, body in ((args.readme, START, END, tables(args.results)),
                                   (args.top_readme, SUMMARY_START, SUMMARY_END, summary(args.results)),
                                   (args.top_readme, DEMO_START, DEMO_END, demo_runs(args.results))):  # fmt: skip
        text = path.read_text()
        new = _fill(text, start, end, body, path)
        stale |= new != text
        if not args.check:
            path.write_text(new)
    if args.check:
        return int(stale)
    print(tables(args.results), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
