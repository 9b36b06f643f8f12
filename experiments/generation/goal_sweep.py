"""Goal accuracy under one set of generation settings (goal read-out, candidates' temperature, guidance, number of
candidates): the quick loop behind the CPU recipe's generation defaults.

    python experiments/generation/goal_sweep.py --run runs/full60/run --split val --temperature 1.6 \\
        --out experiments/generation/results/goal-sweep-recipe60-val-mode-t1.6.json

It generates as `scemos eval generation --select goal` does (the same annotations, start poses, headings and
seeds), but only for the annotations that must move (they start more than 0.5 m from their goal; ``--all``: for
every one, the goal accuracy still of those that must move), and records where each motion ends, where the goal
head put the target at its first segment and the frames whose pelvis leaves the floor or enters furniture (the
evaluation's scene violations, of the annotations generated; per row also split into frames off the floor and
frames inside each object). Its goal accuracy is the evaluation's on the same
settings, at a quarter of the cost. Choose settings on ``--split val``; the test split is for the one chosen.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from scemos_jax import fileio, generation
from scemos_jax.evaluation import generation_eval as ge
from scemos_jax.generation import GOAL_READOUTS, Generator


def sweep(gen, split: str, heading: str, settings: dict, seed: int = 0, oracle_goal: bool = False,
          everyone: bool = False, max_frames: int = 240, progress: bool = True) -> dict:  # fmt: skip
    ds = gen.dataset
    todo = ge.sample_annotations(ds, split, None, seed, heading, max_frames)
    scenes = {s: ge._SceneInfo(ds, s, gen.raster_cell) for s in sorted({x.scene for x in todo})}
    rows, t0 = [], time.perf_counter()
    for k, s in enumerate(todo):
        info = scenes[s.scene]
        seq = ds.sequences[s.seq]
        gt_end = np.asarray(ds.positions[seq.offset + s.end - 1, 0][[0, 2]], np.float64)
        start = info.goal_distance(s.target, np.array(s.pose[:2]), gt_end)
        if start <= ge.GOAL_RADIUS and not everyone:
            continue
        target = info.centre(s.target) if s.target is not None else gt_end
        result, _ = gen.generate(info.scene, ds.texts[s.text], start=s.pose, segments=s.segments, seed=seed + k,
                                 refine="horizontal", allow_inside=True, select="goal",
                                 goal_at=target if oracle_goal else None, **settings)  # fmt: skip
        end = info.goal_distance(s.target, result.positions[-1, 0, [0, 2]], gt_end)
        gt = np.asarray(ds.positions[seq.offset + s.start : seq.offset + s.end, 0][:, [0, 2]], np.float64)
        pelvis, exempt = np.asarray(result.positions[:, 0, [0, 2]], np.float64), info.exempt(s.target, gt)
        bad = info.violations(pelvis, exempt)
        off_floor = info.violations(pelvis, np.ones_like(exempt))  # every box exempt: the floor test alone
        inside = ((pelvis[:, None] > info.lo) & (pelvis[:, None] < info.hi)).all(-1) & ~exempt  # [T, K]
        head = float(np.linalg.norm(result.goals[0] - target)) if s.target is not None else None
        rows.append({"sample": k, "text": ds.texts[s.text], "target": s.target, "segments": s.segments,
                     "start_m": round(start, 3), "end_m": round(end, 3), "frames": len(bad),
                     "violation_frames": int(bad.sum()),
                     "off_floor_frames": int(off_floor.sum()),
                     "inside_frames": {info.names[j]: int(n) for j, n in enumerate(inside.sum(0)) if n},
                     "head_error_m": None if head is None else round(head, 3)})  # fmt: skip
        if progress:
            print(f"{len(rows):4d} sample {k}: {start:.2f} -> {end:.2f} m  {ds.texts[s.text]!r}", flush=True)
    moving = [r for r in rows if r["start_m"] > ge.GOAL_RADIUS]
    reached = sum(r["end_m"] <= ge.GOAL_RADIUS for r in moving)
    heads = [r["head_error_m"] for r in moving if r["head_error_m"] is not None]
    return {
        "split": split, "heading": heading, "seed": seed, "oracle_goal": oracle_goal,
        "settings": {**settings, **generation.GOAL_RULE},
        "planner_step": int(gen.plan_state.step), "all_annotations": everyone, "samples": len(moving),
        "generated": len(rows), "reached": int(reached), "goal_accuracy": reached / max(len(moving), 1),
        "head_within_0.5m": float(np.mean(np.asarray(heads) <= 0.5)) if heads else None,
        "scene_violations": sum(r["violation_frames"] for r in rows) / max(sum(r["frames"] for r in rows), 1),
        "seconds": round(time.perf_counter() - t0, 1), "rows": rows,
    }  # fmt: skip


def run_args(doc: str) -> argparse.ArgumentParser:
    """The parser with what this script and goal_readouts.py share: the run, split, headings and seed."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--split", default="val", choices=("val", "test"))
    p.add_argument("--heading", default="random", choices=ge.PROTOCOLS)
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv=None) -> int:
    p = run_args(__doc__)
    p.add_argument("--goal-readout", default="mode", choices=GOAL_READOUTS)
    p.add_argument("--goal-views", type=int, default=generation.GOAL_VIEWS)
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--guidance", type=float, default=2.0)
    p.add_argument("--candidates", type=int, default=8)
    p.add_argument("--max-candidates", type=int, default=32)
    p.add_argument("--violation-weight", type=float, default=generation.VIOLATION_WEIGHT_M,
                   help="candidate selection's weight of the fraction of violating frames (m)")  # fmt: skip
    p.add_argument("--oracle-goal", action="store_true", help="tell the planner the true target (its ceiling)")
    p.add_argument("--max-frames", type=int, default=240,
                   help="the evaluator's max_frames, which caps the segments (`scemos eval generation` reads it from "
                        "its evaluator; 240 = 3 segments for the evaluators trained here)")  # fmt: skip
    p.add_argument("--all", action="store_true",
                   help="generate for every annotation (the scene violations of all, as the evaluation's)")  # fmt: skip
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    generation.VIOLATION_WEIGHT_M = a.violation_weight  # candidate_scores reads it at each call
    settings = {"goal_readout": a.goal_readout, "goal_views": a.goal_views, "temperature": a.temperature,
                "guidance": a.guidance, "candidates": a.candidates, "max_candidates": a.max_candidates}  # fmt: skip
    rec = sweep(Generator.load(a.run), a.split, a.heading, settings, a.seed, a.oracle_goal, a.all, a.max_frames)
    rec = {"run": str(a.run), "violation_weight_m": a.violation_weight, **rec}
    fileio.write_json(a.out, rec)
    print(f"goal accuracy {rec['goal_accuracy']:.3f} ({rec['reached']} / {rec['samples']}) in {rec['seconds']} s; "
          f"wrote {a.out}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
