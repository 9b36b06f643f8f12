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
# # 01 · The synthetic world and the scene cues
#
# What this shows:
#
# 1. a small synthetic world (3 rooms, one 8-10 s sequence each) and its `scemos data info` summary;
# 2. the top view of one room with one sequence (pelvis path blue → red, a few poses);
# 3. the planner's image cue: one bird's-eye view (BEV) rendered with Mitsuba, at 96 px and 8 samples per pixel;
# 4. the tokenizer's scene cue: the room's height raster (2 cm cells) and the 32 x 32 local heightmaps
#    (±0.6 m, turned with the body) sampled at a few frames, drawn next to the top view.
#
# Open it as a notebook: `pip install jupytext` then `jupyter notebook` (it opens `.py` percent files as
# notebooks), or convert it with `jupytext --to ipynb notebooks/01_world_and_scene_cues.py`. It also runs as a
# script: `python notebooks/01_world_and_scene_cues.py` (about half a minute on 2 CPU cores). Pictures are shown
# inline under IPython and always written to `$SCEMOS_NOTEBOOK_OUT` (default
# `notebook_out/01_world_and_scene_cues/` under the current folder).

# %%
import time

import numpy as np
from PIL import Image, ImageDraw

from nbutil import output_dir, show, tiny_world

OUT = output_dir("01_world_and_scene_cues")
T0 = time.perf_counter()


# %% [markdown]
# ## The world
#
# `build_world` writes a dataset folder (scene meshes + metadata, motion arrays, texts, normalisation
# statistics). Rooms are split train / val / test in that order. A world already in the output folder is reused.

# %%
from scemos_jax.cli import main as scemos
from scemos_jax.data.format import dataset_summary

ds = tiny_world(OUT)
scemos(["data", "info", str(ds.root)])  # the same table as `scemos data info DIR`
summary = dataset_summary(ds)
print("windows per split:", {split: row["windows"] for split, row in summary.items()})

# %% [markdown]
# ## One sequence in its room
#
# We take the sequence with the most kinds of activity (walking, sitting, stepping onto a platform), and a few
# frames of it: the middle of its first walking, standing (idle), seated and standing-up segments.

# %%
from scemos_jax.scene.mesh import load_scene_mesh

segments = {s.id: ds.info["sequences"][s.id]["segments"] for s in ds.sequences}
k = max(range(len(ds.sequences)), key=lambda i: len({g["kind"] for g in segments[ds.sequences[i].id]}))
seq = ds.sequences[k]
meta, mesh = ds.scene_meta(seq.scene), load_scene_mesh(ds.scene_mesh_path(seq.scene))
arrays = ds.sequence_arrays(k)
positions = arrays["positions"]  # [T, 22, 3] world joints, metres, y up
print(f"sequence {seq.id} in {seq.scene} ({seq.split}): {seq.length} frames at {ds.fps} fps")
for g in segments[seq.id]:
    print(f"  frames {g['start']:4d}-{g['stop']:4d}  {g['kind']:<10} {g['object'] or '':<12} {g['text']!r}")

first = {}
for g in segments[seq.id]:
    first.setdefault(g["kind"], (g["start"] + g["stop"]) // 2)
picks = [(kind, first[kind]) for kind in ("walk", "idle", "sit_idle", "stand_up", "step_up") if kind in first][:4]
print("frames shown:", picks)

# %% [markdown]
# ## The planner's image cue: a bird's-eye view
#
# `render_bev` picks the room corner that sees most of a body standing at the character's position and renders
# the room from there, the character marked by a magenta disc. Training renders one view per 0.5 m floor cell
# (`scemos_jax.features.cache.prepare`); here one view at the first chosen frame, small and noisy (96 px, 8 spp;
# the default is 224 px, 16 spp).

# %%
from scemos_jax.scene import bev

at = positions[picks[0][1], 0, [0, 2]]
t = time.perf_counter()
cam = bev.view_camera(mesh, meta, at, resolution=96)
img = bev.render_bev(mesh, meta, at, camera=cam, resolution=96, spp=8)
print(f"BEV: {img.shape} rendered with {bev.select_variant()} in {time.perf_counter() - t:.1f} s, camera at "
      f"{np.round(cam.origin, 2).tolist()} looking at {np.round(cam.target, 2).tolist()}")
show(Image.fromarray(img).resize((288, 288), Image.Resampling.NEAREST), OUT / "bev.png")

# %% [markdown]
# ## The tokenizer's scene cue: height raster and local heightmaps
#
# The height raster holds the top-surface height (world y) of every 2 cm cell of the room, by downward ray
# casting. A local heightmap is a 32 x 32 grid over ±0.6 m around the pelvis, turned with the body's heading,
# read from the raster by bilinear interpolation: `heightmap_from_raster` (NumPy) and `sample_heightmaps` (JAX,
# the one training uses inside jit) give the same values. Row i runs along the body's forward axis, column j
# along its left; the tiles below are drawn as seen from above with the body facing up (black 0 m, white ≥ 1 m).

# %%
import jax.numpy as jnp

from scemos_jax.rotations import heading_of, quat_to_matrix
from scemos_jax.scene.heightmap import heightmap_from_raster, heightmap_points, sample_heightmaps
from scemos_jax.scene.raster import DEFAULT_CELL, RasterStack, dataset_rasters

rasters = dataset_rasters(ds, DEFAULT_CELL, cache_dir=ds.root / "cache" / "rasters")  # cached, as training does
raster = rasters[ds.scene_index[seq.scene]]
print(f"raster cell: {raster.cell:.3f} m")
lo, hi = raster.heights.min(), raster.heights.max()
print(f"raster: {raster.shape[0]} x {raster.shape[1]} cells, heights {lo:.2f}..{hi:.2f} m, "
      f"{raster.outside:.2f} m off the map")

frames = np.array([f for _, f in picks])
root_xz = positions[frames, 0][:, [0, 2]]
heading = heading_of(quat_to_matrix(arrays["rotations"][frames, 0]))  # yaw of the pelvis, radians
maps = heightmap_from_raster(raster, root_xz, heading)  # [K, 32, 32]
stack = RasterStack.from_rasters([raster], [seq.scene])
maps_jax = np.asarray(sample_heightmaps(stack, jnp.zeros(len(frames), jnp.int32), root_xz, heading))
print(f"heightmaps {maps.shape}: NumPy and JAX samplers differ by at most {np.abs(maps - maps_jax).max():.1e} m")
for (kind, f), m in zip(picks, maps):
    under = m[14:18, 14:18].mean()  # the 4 x 4 cells (15 cm) under the pelvis
    print(f"  frame {f:4d} {kind:<9}: pelvis {positions[f, 0, 1]:.2f} m high, heightmap {m.min():.2f}..{m.max():.2f} m,"
          f" under the pelvis {under:.2f} m")
for kind, pose in (("walk", "walking"), ("idle", "standing"), ("sit_idle", "seated")):
    if kind in dict(picks):
        m = maps[[p[0] for p in picks].index(kind)]
        print(f"{pose} ({kind}) heightmap under the pelvis: {m[14:18, 14:18].mean():.3f} m")

# %% [markdown]
# ## Everything in one picture
#
# The top view with the body's position at each chosen frame (numbered) and the square each heightmap covers,
# and the heightmap tiles (same numbers) to its right.

# %%
from scemos_jax import viz

SIZE = 480
TILE = SIZE // len(picks) - 20  # a tile and its caption per chosen frame, stacked beside the top view
top = viz.top_view(mesh, meta, positions, size=SIZE, poses=4)
tcam = viz.Camera.top(meta, SIZE)
draw = ImageDraw.Draw(top)
for n, (f, xz, h) in enumerate(zip(frames, root_xz, heading), 1):
    pts = heightmap_points(xz, h)  # [32, 32, 2] cell centres
    corners = np.array([pts[0, 0], pts[0, -1], pts[-1, -1], pts[-1, 0]])
    uv, _ = tcam.project(np.stack([corners[:, 0], np.full(4, 3.0), corners[:, 1]], -1))
    draw.polygon([tuple(p) for p in uv], outline=(0, 160, 0))
    (u, v), _ = tcam.project(np.array([xz[0], 3.0, xz[1]]))
    draw.ellipse([u - 6, v - 6, u + 6, v + 6], fill=(0, 160, 0))
    draw.text((u + 8, v - 6), str(n), fill=(0, 0, 0))

canvas = Image.new("RGB", (SIZE + TILE + 30, SIZE), (255, 255, 255))
canvas.paste(top, (0, 0))
for n, ((kind, f), m) in enumerate(zip(picks, maps)):
    grey = (np.clip(np.flip(m, (0, 1)) / 1.0, 0, 1) * 255).astype(np.uint8)  # body facing up, its left on the left
    y = n * (TILE + 20)
    canvas.paste(Image.fromarray(grey).resize((TILE, TILE), Image.Resampling.NEAREST), (SIZE + 10, y + 16))
    ImageDraw.Draw(canvas).text((SIZE + 10, y + 2), f"{n + 1}: {kind} (t={f})", fill=(0, 0, 0))
show(canvas, OUT / "top_view_heightmaps.png")
for n, m in enumerate(maps):
    Image.fromarray((np.clip(np.flip(m, (0, 1)), 0, 1) * 255).astype(np.uint8)).save(OUT / f"heightmap_{n}.png")
print(f"done in {time.perf_counter() - T0:.1f} s")
