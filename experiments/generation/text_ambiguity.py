"""How many of a world's annotations name their target ambiguously: another piece of furniture of the room fits
the text too, so no planner can tell from the text which of them the evaluation scores against.

    python experiments/generation/text_ambiguity.py --world runs/cpu60d/world \\
        --out experiments/generation/results/text-ambiguity-rooms60.json
    python experiments/generation/text_ambiguity.py --build 60 --distinct-texts false \\
        --out experiments/generation/results/text-ambiguity-rooms60-before.json

An annotation with a target is ambiguous when another piece of furniture of its room has the target's label and
either the text does not name the target's colour or that piece has the same colour. Counted over the
annotations the evaluation scores for goal accuracy (`scemos eval generation`: those whose true start is more than
0.5 m from the target), per split. ``--build N`` draws the N-room world of `scemos demo` (seed 0, 4 sequences per
room) into a temporary folder first; ``--distinct-texts false`` draws it as worlds were before
``WorldConfig.distinct_texts`` (the same rooms and motions).
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from scemos_jax import fileio
from scemos_jax.data.format import load_dataset
from scemos_jax.data.segments import segment_index
from scemos_jax.evaluation.generation_eval import GOAL_RADIUS
from scemos_jax.evaluation.generation_metrics import footprint_distance


def ambiguous_with(text: str, target, furniture) -> list[str]:
    """Names of the other pieces of ``furniture`` that ``text``, naming ``target``, fits as well."""
    says_colour = re.search(rf"\b{re.escape(target.color_name)}\b", text) is not None
    return [o.name for o in furniture if o.name != target.name and o.label == target.label
            and (not says_colour or o.color_name == target.color_name)]  # fmt: skip


def count(ds, split: str) -> dict:
    """The split's scored annotations with a target, how many are ambiguous, and a few of them."""
    n = amb = 0
    examples = []
    for si, a, b, _ in segment_index(ds, split).tolist():
        seq = ds.sequences[si]
        span = next(t for t in seq.texts if (t.start, t.end) == (a, b))
        if span.target is None:
            continue
        meta = ds.scene_meta(seq.scene)
        furniture = [o for o in meta.objects if o.label not in ("floor", "wall")]
        target = meta.object(span.target)
        start = np.asarray(ds.positions[seq.offset + a, 0][[0, 2]], np.float64)
        lo, hi = np.asarray(target.box_min)[[0, 2]], np.asarray(target.box_max)[[0, 2]]
        if footprint_distance(start, lo, hi) <= GOAL_RADIUS:  # starts within reach: not scored for goals
            continue
        n += 1
        others = ambiguous_with(span.text, target, furniture)
        if others:
            amb += 1
            if len(examples) < 10:
                examples.append({"scene": seq.scene, "text": span.text, "target": target.name, "also_fits": others})
    return {"scored_with_target": n, "ambiguous": amb, "fraction": round(amb / n, 4) if n else None,
            "examples": examples}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--world", help="a dataset folder")
    src.add_argument("--build", type=int, metavar="N", help="draw the N-room world of `scemos demo` first")
    p.add_argument("--distinct-texts", choices=("true", "false"), default="true", help="with --build")
    p.add_argument("--splits", default="train,val,test")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        if a.build:
            from scemos_jax.synth.world import WorldConfig, build_world

            cfg = WorldConfig(num_scenes=a.build, sequences_per_scene=4, distinct_texts=a.distinct_texts == "true")
            ds = build_world(Path(tmp) / "world", cfg, seed=0)
            world = f"scemos demo's {a.build}-room world (seed 0)"
        else:
            ds = load_dataset(a.world)
            world = str(a.world)
        rec = {"world": world, "distinct_texts": ds.info.get("world", {}).get("distinct_texts", False),
               "splits": {s: count(ds, s) for s in a.splits.split(",")}}  # fmt: skip
    fileio.write_json(a.out, rec)
    for s, r in rec["splits"].items():
        print(f"{s}: {r['ambiguous']} of {r['scored_with_target']} scored annotations with a target are ambiguous")
    return 0


if __name__ == "__main__":
    sys.exit(main())
