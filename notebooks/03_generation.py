# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 · Text-driven generation in a held-out room
#
# What this shows: the whole pipeline at toy size. A tiny synthetic world, its scene cues (height rasters, BEV
# views and their image features, text features), the three stages trained for a few steps (the scene-aware
# tokenizer, the text + image → token planner, the trajectory refiner), and `Generator` producing a motion for a
# prompt that names an object of the test room; the result is saved (motion.npz, BVH, GIF) and scored by its end
# distance to the named object.
#
# Open it as a notebook: `pip install jupytext` then `jupyter notebook` (it opens `.py` percent files as
# notebooks), or convert it with `jupytext --to ipynb notebooks/03_generation.py`. It also runs as a script:
# `python notebooks/03_generation.py` (about a minute on 2 CPU cores). Pictures are shown inline under IPython and
# always written to `$SCEMOS_NOTEBOOK_OUT` (default `notebook_out/03_generation/` under the current folder).

# %% [markdown]
# **The motion will look untrained.** Every stage here is a toy (a 1-layer planner, a 32-code tokenizer) trained
# for 4 steps on 3 short sequences, so the body drifts and wobbles and rarely goes where the prompt says: the
# point is the interfaces and the outputs. For the best this project reaches on 2 CPU cores, train a real run
# with `scemos demo --size cpu` (about 2 hours; `make demo` is the 15-minute version) and load its `run/` folder
# with `Generator.load` below; its motion walks, sits and steps plausibly, but in unseen rooms it does not yet
# reach most of the objects its prompts name (measured in experiments/generation/README.md).

# %%
import time

import numpy as np

from nbutil import output_dir, repo_root, show, tiny_world, under_ipython

OUT = output_dir("03_generation")
T0 = time.perf_counter()
REPO = repo_root()

# %% [markdown]
# ## World and scene cues
#
# `prepare` computes (and caches under `world/cache/`) what the planner and the refiner read: the height rasters,
# one BEV render per visited 0.5 m floor cell encoded by the image encoder, and the text features of every
# annotation. Here the renders are small (64 px, 4 spp) and the image encoder is the built-in stand-in
# (`builtin-patchstats`, patch colour statistics) instead of DINOv2.

# %%
from scemos_jax.features.cache import prepare
from scemos_jax.features.encoders import make_image_encoder

ds = tiny_world(OUT)
t = time.perf_counter()
cues = prepare(ds, image_encoder=make_image_encoder("builtin-patchstats"), render_opts={"resolution": 64, "spp": 4},
               progress=False)
print(f"scene cues in {time.perf_counter() - t:.1f} s: {cues}")

# %% [markdown]
# ## The three stages
#
# Each call is what `scemos train <stage> --config ... --workdir RUN/<stage>` runs (a finished run is skipped, an
# interrupted one resumes). The planner finds the tokenizer in its sibling folder `RUN/tokenizer` and the
# dataset, image and text features from it.

# %%
from scemos_jax.training.planner_run import train_planner_main
from scemos_jax.training.refiner_run import train_refiner_main
from scemos_jax.training.tokenizer_run import train_tokenizer_main

RUN = OUT / "run"
data = [f"--config.data.path={ds.root}"]
for name, train, spec, overrides in (
    ("tokenizer", train_tokenizer_main, "experiments/tokenizer/ours.py:tiny", data),
    ("planner", train_planner_main, "experiments/planner/default.py:tiny", []),
    ("refiner", train_refiner_main, "experiments/refiner/default.py:tiny", data),
):
    t = time.perf_counter()
    status = train(f"{REPO / spec}", RUN / name, overrides, progress=False)
    assert status == 0, f"training the {name} stopped with status {status}"
    print(f"trained the {name} ({spec}) in {time.perf_counter() - t:.1f} s")

# %% [markdown]
# ## Generate
#
# `Generator.load` restores the three stages of a run folder and the encoders the planner was trained with. A
# prompt names an object of the test room (held out from training) by its colour and label, as the world's own
# annotations do. Without `start=(x, z, heading)` the body starts at a random free spot of the floor; each
# segment is 80 frames (4 s), and later segments continue from the last tokens of the one before.

# %%
from scemos_jax.generation import Generator

gen = Generator.load(RUN)
scene = next(s.id for s in ds.scenes if s.split == "test")
meta = ds.scene_meta(scene)
obj = next(o for o in meta.objects if o.label not in ("floor", "wall"))
prompt = f"walk to the {obj.color_name} {obj.label}"
result, sc = gen.generate(scene, prompt, segments=2, seed=0)
files = result.save(OUT / "generated", sc)
print(f"{prompt!r} in {scene}: {len(result.positions)} frames, tokens {result.tokens.shape}")
for kind, path in files.items():
    print(f"  {kind}: {path}")


# %% [markdown]
# ## The result
#
# The animation (a corner view of the room, the skeleton in red) and the numbers to check: the ground-plane
# distance from the pelvis to the named object's footprint at the start and the end (0 inside it), and the
# seconds spent per stage (render: the BEV view per segment; encoders: text and image; plan: the planner's
# token sampling; decode: the causal tokenizer decoder; refine: the trajectory refiner). The first call of each
# stage includes its XLA compilation.

# %%
def distance_to_footprint(o, xz) -> float:
    """Ground-plane distance (m) from a point (x, z) to an object's box footprint (0 inside it)."""
    lo, hi = np.asarray(o.box_min)[[0, 2]], np.asarray(o.box_max)[[0, 2]]
    return float(np.linalg.norm(np.maximum(np.maximum(lo - xz, xz - hi), 0.0)))


if under_ipython():
    from IPython.display import Image as IPImage
    from IPython.display import display

    display(IPImage(filename=files["gif"]))

from scemos_jax import viz

top = viz.top_view(sc.mesh, sc.meta, result.positions, size=480)  # pelvis path blue -> red, a few poses
show(top, OUT / "generated" / "top_view.png")
start, end = result.positions[0, 0, [0, 2]], result.positions[-1, 0, [0, 2]]
print(f"start distance to {obj.name}: {distance_to_footprint(obj, start):.3f} m")
print(f"end distance to {obj.name}: {distance_to_footprint(obj, end):.3f} m")
print(f"frames: {len(result.positions)} ({len(result.positions) / result.fps:.1f} s at {result.fps} fps), "
      f"segments start at frames {result.segment_frames.tolist()}")
print("timings (s):", result.timings)
print(f"done in {time.perf_counter() - T0:.1f} s")
