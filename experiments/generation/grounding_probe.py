"""How well the view goal head (``PlannerConfig.goal_head="view"``, models/planner.py GoalGrounding) can find the
named object in rooms it never saw, trained alone (no planner), as a function of the grounding examples it gets.

    python experiments/generation/grounding_probe.py --world runs/recipe/world \
        --grounding runs/recipe/grounding-240x10.npz --out experiments/generation/results/grounding-probe.json

Trains the head (Adam 1e-3, batch 32 motion windows + 32 grounding examples, 3000 steps, seed 0) on the world's
train-split windows with a target, plus the grounding examples of all rooms but the last ``--held-out`` ones,
for each number of grounding rooms in ``--rooms`` (0: the windows alone), and reports the mean error (m) and the
fraction within 0.5 / 1 m on the val and test windows (unseen rooms) and on the held-out grounding rooms.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from scemos_jax import fileio
    from scemos_jax.data.format import load_dataset
    from scemos_jax.data.planner_data import PlannerLoader, image_input
    from scemos_jax.data.windows import STRIDE, WINDOW, window_index
    from scemos_jax.features.cache import find_text_cache, find_view_cache
    from scemos_jax.features.encoders import make_text_encoder
    from scemos_jax.models.planner import GOAL_SCALE_M, GoalGrounding, PlannerConfig
    from scemos_jax.synth.grounding import GroundingSet

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", type=Path, required=True)
    p.add_argument("--grounding", type=Path, required=True)
    p.add_argument("--rooms", default="0,40,200", help="grounding rooms to train on, comma-separated")
    p.add_argument("--held-out", type=int, default=40)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    ds = load_dataset(args.world)
    text, views = find_text_cache(ds), find_view_cache(ds, view="ego")
    s_len = text.tokens.shape[1]

    def windows(split):
        n = len(window_index(ds, split, WINDOW, STRIDE))
        ld = PlannerLoader(ds, split, 1, tokens=np.zeros((n, 1), np.int32), text=text, views=views, shuffle=False,
                           drop_remainder=False, repeat=False)  # fmt: skip
        i = np.flatnonzero(ld.has_goal)
        tid = ld.windows[i, 2]
        return {"tt": np.asarray(text.tokens[tid], np.float32), "tm": np.asarray(text.mask[tid], bool),
                "img": image_input(views.features[ld.view_rows[i]], ld.pose[i]), "goal": ld.goals[i]}  # fmt: skip

    g = GroundingSet(args.grounding)
    feats = make_text_encoder(None).encode(g.texts)

    def examples(idx):
        def pad(a):
            out = np.zeros((len(idx), s_len) + a.shape[2:], a.dtype)
            out[:, : min(s_len, a.shape[1])] = a[g.text[idx], :s_len]
            return out

        pose = np.tile(np.asarray([[0.0, 1.0, 0.0, 0.0]], np.float32), (len(idx), 1))
        return {"tt": pad(np.asarray(feats.tokens, np.float32)), "tm": pad(np.asarray(feats.mask, bool)),
                "img": image_input(g.features[g.view[idx]], pose), "goal": g.goal[idx]}  # fmt: skip

    room = g.room
    n_rooms = int(room.max()) + 1
    evals = {"val": windows("val"), "test": windows("test"),
             "grounding (held-out rooms)": examples(np.flatnonzero(room >= n_rooms - args.held_out))}  # fmt: skip
    train = windows("train")
    cfg = PlannerConfig(codebook_size=1, max_tokens=1, text_dim=text.feature_dim, image_dim=views.feature_dim + 4,
                        image_patches=views.features.shape[1], goal_head="view", goal_weight=1.0)  # fmt: skip
    model = GoalGrounding(cfg)
    opt = optax.adam(1e-3)

    def loss(params, b):
        pred, _ = model.apply(params, b["tt"], b["tm"], b["img"])
        return jnp.mean(jnp.sum(optax.huber_loss(pred, b["goal"] / GOAL_SCALE_M, delta=0.25), axis=-1))

    @jax.jit
    def step(params, state, b):
        grads = jax.grad(loss)(params, b)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    @jax.jit
    def error(params, b):
        return jnp.linalg.norm(model.apply(params, b["tt"], b["tm"], b["img"])[0] * GOAL_SCALE_M - b["goal"], axis=-1)

    record = {"world": str(args.world), "grounding": str(args.grounding), "steps": args.steps, "runs": []}
    for k in (int(v) for v in args.rooms.split(",")):
        if k > n_rooms - args.held_out:
            raise SystemExit(f"--rooms {k}: only {n_rooms - args.held_out} grounding rooms are not held out")
        pool = examples(np.flatnonzero(room < k)) if k else None
        rng = np.random.default_rng(0)
        params = model.init(jax.random.key(0), train["tt"][:2], train["tm"][:2], train["img"][:2])
        state = opt.init(params)
        for _ in range(args.steps):
            b = {key: v[rng.integers(0, len(train["goal"]), 32)] for key, v in train.items()}
            if pool is not None:
                j = rng.integers(0, len(pool["goal"]), 32)
                b = {key: np.concatenate([b[key], pool[key][j]]) for key in b}
            params, state = step(params, state, b)
        run = {"grounding_rooms": k, "grounding_examples": 0 if pool is None else len(pool["goal"])}
        for name, d in evals.items():
            e = np.asarray(error(params, d))
            run[name] = {"error_m": float(e.mean()), "within_0.5m": float(np.mean(e < 0.5)),
                         "within_1m": float(np.mean(e < 1.0)), "n": len(e)}  # fmt: skip
        record["runs"].append(run)
        print(run, flush=True)
    fileio.write_json(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
