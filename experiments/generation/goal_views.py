"""Where the view goal head puts the target when it reads K ego views turned by 360 / K degrees at a time and
pools them (``Generator.generate(goal_views=K)``, models/planner.py: GoalGrounding), against the target.

    python experiments/generation/goal_views.py --run runs/cpu60d/run --split val --views 1,2,4,8 \\
        --out experiments/generation/results/goal-views-recipe60d-val.json

For every annotation of the split whose target must be walked to (start more than 0.5 m from it), at its
evaluation start pose (``--heading`` as `scemos eval generation`), it renders the views as generation does
(``Generator.views``: the first one the planner's own), runs the goal head on the first K of every
``max(views) / K``-th and scores the pooled mean and mode (GOAL_MODE_RADIUS_M) by their distance to the target's
footprint centre. Choose K on ``--split val``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from experiments.generation.goal_sweep import run_args
from scemos_jax import fileio
from scemos_jax import rotations as R
from scemos_jax.evaluation import generation_eval as ge
from scemos_jax.generation import GOAL_READOUTS, Generator


def main(argv=None) -> int:
    p = run_args(__doc__)
    p.add_argument("--views", default="1,2,4,8", help="comma-separated view counts, each dividing the largest")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    counts = sorted({int(v) for v in a.views.split(",")})
    if counts[0] < 1 or any(counts[-1] % k for k in counts):
        raise SystemExit(f"goal_views.py: --views must be positive and divide the largest, got {a.views!r}")
    gen = Generator.load(a.run)
    if not gen.plan_stage.cfg.view_goal or gen.render_opts.get("view") != "ego":
        raise SystemExit(f"goal_views.py: {a.run} has no view goal head on ego views")
    ds = gen.dataset
    todo = [s for s in ge.sample_annotations(ds, a.split, None, a.seed, a.heading, 240) if s.target is not None]
    scenes = {s: ge._SceneInfo(ds, s, gen.raster_cell) for s in sorted({x.scene for x in todo})}
    todo = [s for s in todo if scenes[s.scene].goal_distance(s.target, np.array(s.pose[:2]), None) > ge.GOAL_RADIUS]
    errors = {(k, r): [] for k in counts for r in GOAL_READOUTS}
    t0 = time.perf_counter()
    for n, s in enumerate(todo):
        info = scenes[s.scene]
        x, z, h = s.pose
        _, views = gen.views(info.scene, x, z, h, counts[-1])
        text_f = gen.text_encoder.encode([ds.texts[s.text]])
        for k in counts:
            image = views[None, :: counts[-1] // k]
            for r in GOAL_READOUTS:
                body = gen.predicted_goal(text_f, image if k > 1 else image[:, 0], r)
                w = R.rotate_y(np.array([body[0], 0.0, body[1]], np.float64), h)
                errors[(k, r)].append(float(np.linalg.norm(np.array([x + w[0], z + w[2]]) - info.centre(s.target))))
        if (n + 1) % 25 == 0:
            print(f"{n + 1} / {len(todo)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    rows = {str(k): {r: {"within_0.5m": float(np.mean(np.asarray(errors[(k, r)]) <= 0.5)),
                         "mean_m": float(np.mean(errors[(k, r)])), "median_m": float(np.median(errors[(k, r)]))}
                     for r in GOAL_READOUTS} for k in counts}  # fmt: skip
    rec = {"run": str(a.run), "split": a.split, "heading": a.heading, "seed": a.seed,
           "planner_step": int(gen.plan_state.step), "moving": len(todo), "views": rows,
           "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
    fileio.write_json(a.out, rec)
    for k, row in rows.items():
        print(f"{k} views: " + ", ".join(f"{r} within 0.5 m {v['within_0.5m']:.3f} (mean {v['mean_m']:.2f} m)"
                                         for r, v in row.items()))  # fmt: skip
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
