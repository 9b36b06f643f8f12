"""R-precision of the real motions against their texts at every kept checkpoint of an evaluator run, on val and
test: the curve that picks the evaluator's training length (on val) and gives the ceiling of every generated row
(on test).

    scemos train evaluator --config experiments/evaluator/default.py:cpu --workdir runs/ev-b32 \\
        --config.data.path=runs/cpu60/world --config.train.steps=3000 \\
        --config.train.ckpt_every=250 --config.train.keep_checkpoints=12
    python experiments/evaluator/curve.py --workdir runs/ev-b32 --name "the :cpu evaluator" \\
        --out experiments/generation/results/evaluator-curve-rooms60-b32.json

(``runs/cpu60``: ``scemos demo --size cpu --out runs/cpu60``; the committed curve's run was stopped at step 1651.)

Each point is the protocol of ``scemos eval evaluator`` (pools of 32 distinct texts, 20 repeats) at that step.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from scemos_jax import fileio
from scemos_jax.data.segments import segment_index
from scemos_jax.training.evaluator_run import load_evaluator, text_motion_metrics
from scemos_jax.training.restore import checkpoint_steps


def point(workdir: Path, step: int, splits, ds=None) -> dict:
    ev = load_evaluator(workdir, step=step, dataset=ds)
    out = {"step": step}
    for split in splits:
        segs = segment_index(ev.dataset, split)
        m = ev.embed_segments(segs)
        t = ev.embed_texts(segs[:, 3])
        rp = text_motion_metrics(m, t, segs[:, 3])["r_precision"]
        out[split] = {"top1": rp["top1"]["mean"], "top1_conf95": rp["top1"]["conf95"], "top3": rp["top3"]["mean"]}
    return out, ev.dataset


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, required=True, help="a `scemos train evaluator` workdir")
    ap.add_argument("--name", default="")
    ap.add_argument("--splits", default="val,test")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    steps = checkpoint_steps(args.workdir)
    if not steps:
        raise SystemExit(f"{args.workdir}: no checkpoints")
    ds, points = None, []
    for s in steps:
        p, ds = point(args.workdir, s, args.splits.split(","), ds)
        points.append(p)
        print(f"step {s:>5}: " + ", ".join(f"{k} R@1 {v['top1']:.3f} R@3 {v['top3']:.3f}"
                                           for k, v in p.items() if k != "step"), flush=True)  # fmt: skip
    from scemos_jax.training.restore import saved_config

    cfg = saved_config(args.workdir, "evaluator")
    best = max(points, key=lambda p: p["val"]["top1"]) if "val" in points[0] else None
    rec = {"name": args.name or args.workdir.name, "workdir": str(args.workdir), "dataset": str(cfg.data.path),
           "model": dict(cfg.model), "optim": dict(cfg.optim), "batch_size": int(cfg.train.batch_size),
           "points": points, "best_on_val": best and best["step"]}  # fmt: skip
    if best is not None:
        print(f"best on val: step {best['step']} (test R@1 {best.get('test', {}).get('top1', float('nan')):.3f})")
    if args.out:
        fileio.write_json(args.out, rec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
