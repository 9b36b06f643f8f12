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
# # 02 · The scene-aware motion tokenizer
#
# What this shows: a tiny VQ-VAE tokenizer (`experiments/tokenizer/ours.py:tiny`: 32-code codebook, width 32)
# trained for a few steps on a tiny synthetic world, restored from its run folder, one test window turned into
# its 20 token ids (one per 4 frames) and decoded back with the heightmaps under the body as the scene cue, the
# reconstruction drawn against the ground truth, and `scemos eval tokenizer` on the test split (MPJPE, MPJVE,
# contact, penetration, codebook usage). After so few steps the reconstruction is poor: this is about the
# interfaces, not the quality (`scemos demo` trains the `:cpu` size for 1000 steps).
#
# Open it as a notebook: `pip install jupytext` then `jupyter notebook` (it opens `.py` percent files as
# notebooks), or convert it with `jupytext --to ipynb notebooks/02_tokenizer.py`. It also runs as a script:
# `python notebooks/02_tokenizer.py` (under a minute on 2 CPU cores). Pictures are shown inline under IPython and
# always written to `$SCEMOS_NOTEBOOK_OUT` (default `notebook_out/02_tokenizer/` under the current folder).

# %%
import time

import numpy as np
from PIL import Image, ImageDraw

from nbutil import output_dir, repo_root, show, tiny_world

OUT = output_dir("02_tokenizer")
T0 = time.perf_counter()
REPO = repo_root()

# %% [markdown]
# ## A tiny world
#
# The tokenizer's scene cue is the local heightmap under the body, read from each room's height raster; the
# training run computes the rasters itself (and caches them in `world/cache/rasters/`), so unlike the planner
# it needs no `prepare` step.

# %%
ds = tiny_world(OUT)
print(f"world at {ds.root}: {len(ds.scenes)} rooms, {ds.num_frames} frames")

# %% [markdown]
# ## Training
#
# `train_tokenizer_main` is what `scemos train tokenizer --config ... --workdir ...` runs: it writes the locked
# `config.json`, `logs/metrics.jsonl` and `checkpoints/<step>/` into the workdir, and resumes (or skips, when
# finished) a run already there. Overrides are the command line's `--config.key=value`.

# %%
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.tokenizer_run import train_tokenizer_main

WORKDIR = OUT / "tokenizer"
STEPS = 60  # the :tiny config's 4 steps, and more: a step takes ~0.1 s here, compiling it ~15 s
overrides = [f"--config.data.path={ds.root}", f"--config.train.steps={STEPS}", "--config.train.log_every=10",
             f"--config.train.ckpt_every={STEPS}"]
t = time.perf_counter()
status = train_tokenizer_main(f"{REPO}/experiments/tokenizer/ours.py:tiny", WORKDIR, overrides, progress=False)
assert status == 0, f"training stopped with status {status}"
print(f"trained {STEPS} steps in {time.perf_counter() - t:.1f} s")
for rec in read_metrics(WORKDIR / "logs"):
    if "train/loss" in rec:
        print(f"  step {rec['step']:3d}: loss {rec['train/loss']:.3f}, MPJPE {rec['train/mpjpe_mm']:.0f} mm, "
              f"code usage {rec['train/usage']:.2f}")

# %% [markdown]
# ## Restore, tokenize one test window, decode it back
#
# `load_tokenizer` rebuilds the stage from the saved config, with its context (the rasters and the feature
# statistics), and reads the latest checkpoint. A window is 80 frames (4 s) in its own frame: it starts at the
# origin facing +Z, and its start pose `(x0, z0, heading0)` maps it back to the world. `encode_tokens` sees only
# the motion; `decode_tokens` gets the token ids and one heightmap per token (here from the ground-truth roots,
# as in training and in `scemos eval tokenizer`).

# %%
from scemos_jax import motion
from scemos_jax.data.windows import WindowLoader
from scemos_jax.evaluation.tokenizer_eval import interaction_windows
from scemos_jax.models.tokenizer import denormalize
from scemos_jax.training.restore import load_tokenizer

stage, state, context, config, ds = load_tokenizer(WORKDIR)
K = stage.cfg.codebook_size
loader = WindowLoader(ds, "test", 1, length=config.data.window, stride=config.data.stride, shuffle=False,
                      drop_remainder=False, repeat=False, normalize=config.data.normalize)
inter = interaction_windows(ds, loader.windows, config.data.window)  # windows where the body sits or steps
w = int(np.flatnonzero(inter)[0]) if inter is not None and inter.any() else 0
batch = loader.batch(np.array([w]))
seq = ds.sequences[int(loader.windows[w, 0])]
print(f"test window {w}: {seq.id} frames {loader.windows[w, 1]}..{loader.windows[w, 1] + config.data.window - 1}, "
      f"text {ds.texts[batch['text'][0]]!r}")

tokens = np.asarray(stage.encode_tokens(state, batch, context))  # [1, 20] int32
cue = stage.scene_cue(batch, context)  # [1, 20, 32, 32] heightmaps at the ground-truth roots
recon = stage.decode_tokens(state, tokens, cue)  # [1, 80, 268] normalised features
mean, std = context["norm_mean"], context["norm_std"]
pred = np.asarray(motion.decode_world_positions(denormalize(recon, mean, std), batch["start"]))[0]  # [80, 22, 3]
gt = np.asarray(motion.decode_world_positions(denormalize(batch["features"], mean, std), batch["start"]))[0]
print("token ids:", tokens[0].tolist())
print(f"codes used by this window: {len(np.unique(tokens))} of {K}")
print(f"window MPJPE: {1000 * np.linalg.norm(pred - gt, axis=-1).mean():.0f} mm, pelvis end error "
      f"{1000 * np.linalg.norm(pred[-1, 0] - gt[-1, 0]):.0f} mm")

# %% [markdown]
# ## Reconstruction against the ground truth
#
# Left: the ground truth (blue) at 5 frames of the window; middle: the reconstruction (red) at the same frames,
# from the same camera; right: both pelvis paths from above.

# %%
from scemos_jax import viz
from scemos_jax.scene.mesh import load_scene_mesh

mesh, meta = load_scene_mesh(ds.scene_mesh_path(seq.scene)), ds.scene_meta(seq.scene)
SIZE = 320
cam = viz.Camera.corner(viz.animation_bounds(mesh, gt, reach=1.0), SIZE)
bg = viz.draw_scene(mesh, meta, cam)
panels = []
for name, pos, color in (("ground truth", gt, (30, 60, 200)), ("reconstruction", pred, (200, 30, 30))):
    im = bg.copy()
    for f in np.linspace(0, len(pos) - 1, 5).astype(int):
        viz.draw_skeleton(im, cam, pos[f], color=color, width=2)
    ImageDraw.Draw(im).text((8, 8), name, fill=(0, 0, 0))
    panels.append(im)
top = viz.draw_scene(mesh, meta, tcam := viz.Camera.top(meta, SIZE))
d = ImageDraw.Draw(top)
for pos, color in ((gt, (30, 60, 200)), (pred, (200, 30, 30))):
    uv, _ = tcam.project(pos[:, 0] + [0, 3.0, 0])
    d.line([tuple(p) for p in uv], fill=color, width=3)
d.text((8, 8), "pelvis paths (blue: truth, red: reconstruction)", fill=(0, 0, 0))
panels.append(top)
canvas = Image.new("RGB", (3 * SIZE, SIZE), (255, 255, 255))
for i, p in enumerate(panels):
    canvas.paste(p, (i * SIZE, 0))
show(canvas, OUT / "reconstruction.png")

# %% [markdown]
# ## `scemos eval tokenizer` on the test split
#
# Every test window reconstructed through the codebook and scored against the scenes' rasters (see
# `scemos_jax/evaluation/tokenizer_eval.py` for the definitions); the record is written to
# `tokenizer/eval_test.json`. Codebook usage is the fraction of the K codes the split's windows use.

# %%
import json

from scemos_jax.evaluation.tokenizer_eval import eval_path, eval_tokenizer_main

eval_tokenizer_main(WORKDIR, "test", progress=False)
record = json.loads(eval_path(WORKDIR, "test").read_text())
for key, value in record["metrics"].items():
    print(f"  {key:<22} {value:10.3f}")
print(f"codebook usage: {record['metrics']['codebook_usage']:.3f}")
print(f"done in {time.perf_counter() - T0:.1f} s")
