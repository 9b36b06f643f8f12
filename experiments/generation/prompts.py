"""Prompts naming the furniture of every test room, generated with a run: how far each motion ends from its object.

    python experiments/generation/prompts.py --run runs/cpu60/run --per-room 2 \
        --out experiments/generation/results/prompts-cpu-rooms60.json [--save runs/tries]

For each test room of the run's dataset, ``--per-room`` prompts from the world's own templates ("approach the
<colour> <object>", "sit on the armchair", ...; scemos_jax.demo's prompt draw, seed 0) are generated as a user
would: two segments from the default start (a free spot drawn with the seed, facing +z), the best of
``--candidates`` plans per segment up to ``--max-candidates``, picked by ``--select``. The JSON lists, per prompt,
the ground-plane distance from the first and the last frame's pelvis to the object's footprint, and the count of
prompts that start out of reach (> 0.5 m) and end within it. ``--save DIR`` also writes each motion's files
(GIF, BVH, glTF).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import numpy as np

    from scemos_jax import fileio
    from scemos_jax.demo import _distance_to_object, _prompts
    from scemos_jax.evaluation.generation_eval import GOAL_RADIUS
    from scemos_jax.generation import SELECTIONS, Generator

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--per-room", type=int, default=2)
    p.add_argument("--candidates", type=int, default=8)
    p.add_argument("--max-candidates", type=int, default=32)
    p.add_argument("--select", default="scene", choices=SELECTIONS, help="what picks the best plan (as generate's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", type=Path, default=None, help="write each motion's files into DIR/<room>_<k>")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    gen = Generator.load(args.run)
    ds = gen.dataset
    rng = np.random.default_rng(args.seed)
    rows = []
    for scene in [s.id for s in ds.scenes if s.split == "test"]:
        meta = ds.scene_meta(scene)
        for k, (prompt, obj) in enumerate(_prompts(ds, scene, rng, args.per_room)):
            t = time.perf_counter()
            result, sc = gen.generate(scene, prompt, segments=2, seed=args.seed + k, candidates=args.candidates,
                                      max_candidates=args.max_candidates, select=args.select)  # fmt: skip
            start, end = result.positions[0, 0, [0, 2]], result.positions[-1, 0, [0, 2]]
            rows.append({"scene": scene, "prompt": prompt, "object": obj,
                         "start_distance_m": round(_distance_to_object(meta, obj, start), 3),
                         "end_distance_m": round(_distance_to_object(meta, obj, end), 3)})  # fmt: skip
            if args.save:
                result.save(args.save / f"{scene}_{k}", sc)
            print(f"{scene} {prompt!r}: {rows[-1]['start_distance_m']} -> {rows[-1]['end_distance_m']} m from {obj} "
                  f"({time.perf_counter() - t:.1f} s)", flush=True)  # fmt: skip
    away = [r for r in rows if r["start_distance_m"] > GOAL_RADIUS]
    reached = [r for r in away if r["end_distance_m"] <= GOAL_RADIUS]
    fileio.write_json(args.out, {"run": str(args.run), "dataset": str(ds.root), "candidates": args.candidates,
                                 "max_candidates": args.max_candidates, "select": args.select, "seed": args.seed,
                                 "prompts": rows,
                                 "start_out_of_reach": len(away), "reached": len(reached)})  # fmt: skip
    print(f"{len(reached)} of the {len(away)} prompts that start out of reach end within {GOAL_RADIUS} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
