"""Where the view goal head puts the target, read out of its attention in different ways, against where the
target is: the attention-weighted mean (what training fits), its mode nearest the mean at several radii (the
mean shift of ``scemos_jax.models.planner.attention_mode``) and, as a contrast, the mean of the patches near the
attention's single highest patch.

    python experiments/generation/goal_readouts.py --run runs/full60/run --split val \\
        --out experiments/generation/results/goal-readouts-recipe60-val.json

For every annotation of the split with a target object, at its evaluation start pose (``--heading`` as `scemos
eval generation`), it renders the ego view, runs the goal head once and scores each read-out's distance to the
target's footprint centre: the fraction within 0.5 m, over all those annotations and over the ones that must
move (start more than 0.5 m from the target). Choose the radius on ``--split val``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from experiments.generation.goal_sweep import run_args
from scemos_jax import fileio
from scemos_jax import rotations as R
from scemos_jax.data.planner_data import image_input, pose_channels
from scemos_jax.evaluation import generation_eval as ge
from scemos_jax.generation import Generator
from scemos_jax.models.planner import attention_mode, view_to_body
from scemos_jax.scene.bev import camera_yaw, render_bev, view_camera

RADII = (0.5, 0.75, 1.0, 1.5)


def readouts(att: np.ndarray, table: np.ndarray) -> dict[str, np.ndarray]:
    """View-frame points [2] of one attention [P] over the patch positions ``table`` [P, 2]."""
    mean = att @ table
    out = {"mean": mean}
    for r in RADII:
        out[f"mode {r:g} m"] = np.asarray(attention_mode(jnp.asarray(att[None]), jnp.asarray(table),
                                                         jnp.asarray(mean[None]), r))[0]  # fmt: skip
    near = np.linalg.norm(table - table[np.argmax(att)], axis=1) <= 1.0
    out["highest patch's 1 m"] = (att * near) @ table / np.sum(att * near)
    return out


def main(argv=None) -> int:
    p = run_args(__doc__)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    gen = Generator.load(a.run)
    ds = gen.dataset
    todo = [s for s in ge.sample_annotations(ds, a.split, None, a.seed, a.heading, 240) if s.target is not None]
    scenes = {s: ge._SceneInfo(ds, s, gen.raster_cell) for s in sorted({x.scene for x in todo})}
    table = np.asarray(gen.plan_state.params["grounding"]["patch_xz"], np.float64)
    errors, moving = {}, []
    for n, s in enumerate(todo):
        info = scenes[s.scene]
        x, z, h = s.pose
        target = info.centre(s.target)
        cam = view_camera(info.scene.mesh, info.scene.meta, (x, z), h, **gen.render_opts)
        img = render_bev(info.scene.mesh, info.scene.meta, (x, z), camera=cam, **gen.render_opts)
        pose = pose_channels(np.array([[x, z, h]]), np.array([[x, z]]), np.array([camera_yaw(cam)]))
        image = jnp.asarray(image_input(gen.image_encoder.encode(img[None]), pose), jnp.float32)
        text, mask = gen._text(gen.text_encoder.encode([ds.texts[s.text]]))
        _, att = gen._goal_fn(gen.plan_state.params, text, mask, image, None)
        for name, pv in readouts(np.asarray(att, np.float64)[0], table).items():
            body = np.asarray(view_to_body(jnp.asarray(pv[None], jnp.float32), image[:, 0, -4:]), np.float64)[0]
            w = R.rotate_y(np.array([body[0], 0.0, body[1]]), h)
            errors.setdefault(name, []).append(float(np.linalg.norm(np.array([x + w[0], z + w[2]]) - target)))
        moving.append(info.goal_distance(s.target, np.array([x, z]), None) > ge.GOAL_RADIUS)
        if (n + 1) % 50 == 0:
            print(f"{n + 1} / {len(todo)}", flush=True)
    mv = np.asarray(moving)
    rows = {name: {"within_0.5m": float(np.mean(np.asarray(e) <= 0.5)),
                   "within_0.5m_moving": float(np.mean(np.asarray(e)[mv] <= 0.5)),
                   "mean_m": float(np.mean(e)), "median_m": float(np.median(e))}
            for name, e in errors.items()}  # fmt: skip
    rec = {"run": str(a.run), "split": a.split, "heading": a.heading, "seed": a.seed,
           "planner_step": int(gen.plan_state.step), "annotations": len(todo), "moving": int(mv.sum()),
           "readouts": rows}  # fmt: skip
    fileio.write_json(a.out, rec)
    for name, r in rows.items():
        print(f"{name:22s} within 0.5 m: {r['within_0.5m']:.3f} (moving {r['within_0.5m_moving']:.3f}), "
              f"mean {r['mean_m']:.2f} m")  # fmt: skip
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
