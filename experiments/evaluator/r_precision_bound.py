"""The highest R-precision any motion-only evaluator can reach on a world's split: the ceiling of the paper's
metric there, whatever evaluator is trained.

    python experiments/evaluator/r_precision_bound.py --world runs/cpu60/world \\
        --name "scemos demo's 60-room world (seed 0)" \\
        --out experiments/generation/results/r-precision-bound-rooms60-seed0.json

The synthetic world draws a text in three steps: the motion's kind of action and the object it acts on, then a
template of that kind, a synonym of the object's label and (some of the time, or always where the room has a
second object of its label) its colour. Template, synonym and colour are drawn after the motion and do not change
it, so a motion tells at most its *class*: the kind and the object's label. An evaluator that sees only the motion
can do no better than rank the texts of a pool by ``P(text | class of the motion)``. This script scores that
Bayes-optimal ranking (``generation_metrics.r_precision_bound``) under the protocol of ``scemos eval generation``
(pools of the true text and 31 other distinct texts of the split, 20 repeats; ties in random order), with
``P(text | class)`` counted over every split of the world, for these readings of the class:

- ``kind_label``: the kind and the object's label always (an evaluator that knows from the motion alone whether
  a walk went to a chair or to a table: more than the motion can show, so an upper bound);
- ``kind_touch``: the object's label only for kinds whose body touches the object (sit, lie, step up or down,
  stand up, stay seated); a walk to an object is known only as a walk to some object;
- ``motion``: as ``kind_touch``, but a walk to an object is the same as a walk to a free spot ("take a walk": the
  world's walks to furniture and to free points are one path-following motion that stops at its end), and a chair,
  a sofa and a stool are one "seat" (the world's seats span the same heights: on the 60-room world of seed 0 the
  pelvis of "stay seated" is at 0.47-0.73, 0.48-0.74 and 0.47-0.74 m on them, 5th-95th percentiles), so that
  only stairs and platforms, which differ in their steps, keep their label: what the motion of this world shows;
- ``kind``: the kind alone (an evaluator that cannot tell a chair's seat from a stool's by the motion).

The Bayes ranking orders the texts of a class by how often they come with it. A contrastive evaluator
(InfoNCE) learns instead how much more likely a text is with the motion than without, ``P(text | motion) /
P(text)``, which is the same for every text of the motion's class: it ranks them in no order of frequency. Each
reading is therefore also scored ``blind`` to frequencies (every text of a class equally likely): the ceiling of an
evaluator that recognises the class and nothing else.

``--evaluator DIR`` also scores a trained evaluator on the same motions: its R-precision, and per reading how often
the text nearest to a motion is of the motion's class. The record also gives the number of classes, and the
``text`` reading (each text its own class: an evaluator
that reads colours and synonyms from the motion, R@1 = 1) as a check of the scoring.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from scemos_jax import fileio
from scemos_jax.data.format import load_dataset
from scemos_jax.data.segments import segment_index
from scemos_jax.evaluation import generation_metrics as gm
from scemos_jax.training.evaluator_run import R_PRECISION_REPEATS

POOL = 32
TOP_K = 3
TOUCH = ("sit", "sit_idle", "stand_up", "step_up", "step_down", "lie", "reach")
SEATS = ("chair", "sofa", "stool")
READINGS = ("kind_label", "kind_touch", "motion", "kind", "text")


def annotation_classes(ds, split: str | None = None) -> list[tuple[int, str, str | None]]:
    """(text index, kind, target label) of every annotation of ``split`` (all splits for None), in the order of
    ``segment_index``."""
    splits = [split] if split else sorted({s.split for s in ds.scenes})
    out = []
    for sp in splits:
        for si, a, b, tid in segment_index(ds, sp).tolist():
            seq = ds.sequences[si]
            span = next(t for t in seq.texts if (t.start, t.end) == (a, b) and ds.text_index[t.text] == tid)
            label = ds.scene_meta(seq.scene).object(span.target).label if span.target else None
            out.append((int(tid), span.interaction or "", label))
    return out


def class_of(kind: str, label: str | None, reading: str, tid: int):
    """The class of an annotation (kind, target label, text index ``tid``) under ``reading`` (module docstring)."""
    if reading == "text":
        return tid
    if reading == "kind":
        return (kind, label is not None)
    if reading in ("kind_touch", "motion") and kind not in TOUCH:
        if reading == "motion" and kind in ("walk_to", "walk"):
            return ("walk", None)
        return (kind, label is not None)
    if reading == "motion" and label in SEATS:
        return (kind, "seat")
    return (kind, label)


def bound(test, every, reading: str, *, blind: bool = False, repeats: int = R_PRECISION_REPEATS,
          seed: int = 0) -> dict:  # fmt: skip
    """``generation_metrics.r_precision_bound`` of the ``test`` rows under ``reading``, with ``P(text | class)``
    counted over ``every`` row (``blind``: every text of a class equally likely), repeated as ``scemos eval
    generation`` repeats R-precision."""
    counts = Counter((class_of(k, lab, reading, t), t) for t, k, lab in every)
    if blind:
        counts = dict.fromkeys(counts, 1)
    ids = [t for t, _, _ in test]
    classes = [class_of(k, lab, reading, t) for t, k, lab in test]
    out = gm.repeated(lambda rng: gm.r_precision_bound(ids, classes, counts=counts, pool_size=POOL, top_k=TOP_K,
                                                       rng=rng), repeats, seed)  # fmt: skip
    out["classes"] = len(set(classes))
    return out


def evaluator_classes(workdir: Path, ds, split: str, test, every) -> dict:
    """A trained evaluator on the split's real motions: its R-precision, and per reading how often the text
    nearest to a motion (among the split's distinct texts) is of the motion's class: where it falls short of the
    bound, recognising the class or ranking the texts within it. A text said of several classes is of each."""
    from scemos_jax.training.evaluator_run import load_evaluator, text_motion_metrics

    ev = load_evaluator(workdir, dataset=ds)
    segs = segment_index(ds, split)
    m = ev.embed_segments(segs)
    rp = text_motion_metrics(m, ev.embed_texts(segs[:, 3]), segs[:, 3])["r_precision"]
    tids = np.unique(segs[:, 3])
    table = ev.embed_texts(tids)
    nearest = tids[((m[:, None, :] - table[None]) ** 2).sum(-1).argmin(1)]
    said = {}  # text -> the (kind, label) pairs it is said of anywhere ("stand up" of chairs, sofas and stools)
    for t, k, lab in every:
        said.setdefault(t, set()).add((k, lab))
    out = {"workdir": str(workdir), "step": int(ev.state.step), "top1": rp["top1"]["mean"],
           "top3": rp["top3"]["mean"], "nearest_text_of_the_class": {}}  # fmt: skip
    for reading in READINGS:
        same = [class_of(k, lab, reading, t) in {class_of(*kl, reading, int(n)) for kl in said[int(n)]}
                for n, (t, k, lab) in zip(nearest, test)]  # fmt: skip
        out["nearest_text_of_the_class"][reading] = float(np.mean(same))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", type=Path, required=True, help="a dataset folder (scemos data synth)")
    ap.add_argument("--name", help="the world's label in the tables (default: the folder)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--evaluator", type=Path, help="also score this `scemos train evaluator` workdir's classes")
    ap.add_argument("--out", type=Path, help="write the record here (JSON)")
    args = ap.parse_args(argv)
    ds = load_dataset(args.world)
    test, every = annotation_classes(ds, args.split), annotation_classes(ds)
    if any(k == "" for _, k, _ in test):
        raise SystemExit(f"{args.world}: annotations without an 'interaction' field: the bound needs the world's kinds")
    rec = {"world": args.name or str(args.world), "split": args.split, "annotations": len(test),
           "distinct_texts": len({t for t, _, _ in test}), "pool_size": POOL, "seed": args.seed}  # fmt: skip
    for reading in READINGS:
        r = rec[reading] = bound(test, every, reading, seed=args.seed)
        r["blind"] = bound(test, every, reading, blind=True, seed=args.seed)
        print(f"{reading:>10}: R@1 {r['top1']['mean']:.3f} +- {r['top1']['conf95']:.3f}, R@3 {r['top3']['mean']:.3f} "
              f"({r['classes']} classes); blind to text frequencies R@1 {r['blind']['top1']['mean']:.3f}")  # fmt: skip
    if args.evaluator:
        e = rec["evaluator"] = evaluator_classes(args.evaluator, ds, args.split, test, every)
        print(f"evaluator step {e['step']}: R@1 {e['top1']:.3f}; nearest text of the motion's class: "
              + ", ".join(f"{k} {v:.3f}" for k, v in e["nearest_text_of_the_class"].items()))  # fmt: skip
    if args.out:
        fileio.write_json(args.out, rec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
