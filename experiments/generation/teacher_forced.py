"""Teacher-forced accuracy of a run's planner on the windows of training rooms against unseen rooms (issue 10's
step (c): does the planner learn or memorise?).

    python experiments/generation/teacher_forced.py --run runs/table1/ours --label ours \
        --out experiments/generation/results/teacher-forced-ours.json

For each split the planner's loss and next-token accuracy with the true previous tokens (no dropout, no CFG
dropping) over every window that has a text, with the features the planner was trained on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import jax

    from scemos_jax import io
    from scemos_jax.data.format import load_dataset
    from scemos_jax.data.planner_data import PlannerLoader
    from scemos_jax.training.loop import array_fields
    from scemos_jax.training.planner_run import load_planner, planner_caches, split_tokens

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--label", default=None)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    stage, state, config = load_planner(args.run / "planner")
    ds = load_dataset(config.data.path)
    text, views = planner_caches(config, ds)
    step = jax.jit(stage.eval_step)
    out = {"run": str(args.run), "label": args.label or args.run.name, "planner_step": int(state.step), "splits": {}}
    for split in ("train", "val", "test"):
        tokens = split_tokens(args.run / "tokenizer", ds, split, config.data.stride, step=config.tokenizer_step)
        loader = PlannerLoader(ds, split, 32, tokens=tokens, text=text, views=views, text_input=stage.cfg.text_input,
                               length=config.data.window, stride=config.data.stride, shuffle=False,
                               drop_remainder=False, repeat=False)  # fmt: skip
        sums, n = {}, 0
        for batch in loader:
            m = jax.device_get(step(state.params, array_fields(batch)))
            k = int(batch["mask"].sum())
            for key, v in m.items():
                sums[key] = sums.get(key, 0.0) + float(v) * k
            n += k
        out["splits"][split] = {"windows": n, **{k: v / n for k, v in sums.items()}}
        print(split, out["splits"][split])
    io.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
