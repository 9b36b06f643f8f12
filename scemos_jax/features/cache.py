"""The feature cache of a dataset: height rasters, bird's-eye views with their image features, text features.

``scemos data prepare DIR`` fills ``DIR/cache/``::

    rasters/<scene>.raster-<cell>mm.npz     height rasters (scemos_jax/scene/raster.py)
    text/<key>/                           text features of every distinct text of the dataset
        key.json                          encoder id, max length, the texts in Dataset.texts order
        tokens.npy [T, S, C] float16, mask.npy [T, S] bool, pooled.npy [T, C] float32
    views/<key>/                          BEV renders' image features
        key.json                          image encoder id, render settings (id and options), view cell size
        views.json                        per view: scene, cell (ix, iz), render point (x, z), camera
        features.npy [V, P, C] float32    image features per view (P = 49, or 49 + the encoder's fine grid)
        images/<scene>.png                one example render per scene, for inspection

Which views are rendered (the rule that bounds their count): the floor is divided into square cells of
``view_cell`` metres (default 0.5 m); a view is rendered for every (scene, cell) that the pelvis of any frame of
the dataset visits, with the character marker at the cell centre. A scene therefore has at most its floor area
/ view_cell^2 views (about 100-250 for the built-in rooms), whatever the number of sequences. A window uses
the view of the cell under its first frame (``view_of``). With the ego view (render option ``view="ego"``,
scemos_jax/scene/bev.py), whose image turns with the body, a view is rendered per visited (scene, cell,
heading bin) -- ``HEADING_BINS`` bins of 45 degrees, the camera turned to the bin's centre -- and a window uses
the one of its first frame's cell and heading.

``key`` is a hash of everything that determines the content (encoder ids and settings, render settings, the
cell size), so features of different encoders or renders never mix: a different encoder writes a different
folder, and training records the ids in its checkpoints. Views are computed in chunks, each written
atomically, so an interrupted ``prepare`` continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from scemos_jax.data.format import Dataset
from scemos_jax.fileio import write_json, write_npy, write_npz

VIEW_CELL = 0.5
CHUNK = 32  # views per resumable chunk
HEADING_BINS = 8  # ego views: one per 45 degrees of heading


def heading_bin(heading) -> np.ndarray:
    """Bin [..] int64 of headings (radians): bin b covers [-pi + b * 2pi / HEADING_BINS, ... + 2pi / HEADING_BINS)."""
    width = 2 * np.pi / HEADING_BINS
    return np.floor((np.asarray(heading, np.float64) + np.pi) / width).astype(np.int64) % HEADING_BINS


def bin_heading(b) -> np.ndarray:
    """The centre heading (radians) of heading bins."""
    return -np.pi + (np.asarray(b, np.float64) + 0.5) * 2 * np.pi / HEADING_BINS


class CacheError(ValueError):
    """A missing or mismatched cache; the message names the folder and what to run."""


def _key(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------- text


@dataclasses.dataclass(frozen=True)
class TextCache:
    """Text features of ``Dataset.texts`` (row i = text i)."""

    encoder_id: str
    tokens: np.ndarray  # [T, S, C] float16
    mask: np.ndarray  # [T, S] bool
    pooled: np.ndarray  # [T, C] float32

    @property
    def feature_dim(self) -> int:
        return int(self.pooled.shape[-1])


def text_cache_dir(ds: Dataset, encoder) -> Path:
    return ds.root / "cache" / "text" / _key({"encoder": encoder.id, "texts": list(ds.texts)})


def prepare_text(ds: Dataset, encoder, *, batch: int = 64, progress: bool = True) -> TextCache:
    """Computes (or loads) the text features of every distinct text of ``ds``."""
    folder = text_cache_dir(ds, encoder)
    if (folder / "key.json").exists():
        return load_text_cache(ds, encoder.id, folder)
    toks, masks, pooled = [], [], []
    texts = list(ds.texts)
    for i in tqdm(range(0, len(texts), batch), desc="text features", disable=not progress):
        f = encoder.encode(texts[i : i + batch])
        toks.append(np.asarray(f.tokens, np.float16))
        masks.append(np.asarray(f.mask, bool))
        pooled.append(np.asarray(f.pooled, np.float32))
    dim = encoder.feature_dim
    s = toks[0].shape[1] if toks else 1
    arrays = {
        "tokens": np.concatenate(toks) if toks else np.zeros((0, s, dim), np.float16),
        "mask": np.concatenate(masks) if masks else np.zeros((0, s), bool),
        "pooled": np.concatenate(pooled) if pooled else np.zeros((0, dim), np.float32),
    }
    for name, a in arrays.items():
        write_npy(folder / f"{name}.npy", a)
    write_json(folder / "key.json", {"encoder": encoder.id, "texts": texts})  # last: marks the folder complete
    return TextCache(encoder.id, arrays["tokens"], arrays["mask"], arrays["pooled"])


def load_text_cache(ds: Dataset, encoder_id: str, folder: Path | None = None) -> TextCache:
    """The text features of ``ds`` for the encoder ``encoder_id``; CacheError when they were not prepared."""
    base = ds.root / "cache" / "text"
    if folder is None:
        folder = base / _key({"encoder": encoder_id, "texts": list(ds.texts)})
    if not (folder / "key.json").exists():
        have = sorted(p.name for p in base.glob("*")) if base.exists() else []
        raise CacheError(
            f"{folder}: no text features for encoder {encoder_id!r} (have {have}); run `scemos data prepare {ds.root}`"
        )
    key = json.loads((folder / "key.json").read_text())
    if key["encoder"] != encoder_id or key["texts"] != list(ds.texts):
        raise CacheError(f"{folder / 'key.json'}: made for another encoder or another set of texts")
    arrays = {n: np.load(folder / f"{n}.npy") for n in ("tokens", "mask", "pooled")}
    if not len(arrays["pooled"]) == len(ds.texts) == len(arrays["tokens"]):
        raise CacheError(f"{folder}: {len(arrays['pooled'])} rows for {len(ds.texts)} texts")
    return TextCache(encoder_id, arrays["tokens"], arrays["mask"].astype(bool), arrays["pooled"])


# ------------------------------------------------------------------------------------------------ views


@dataclasses.dataclass(frozen=True)
class ViewCache:
    """Image features of the dataset's views, and the lookup from window start to view."""

    key: dict
    views: list[dict]  # scene, ix, iz, [hb,] x, z, yaw, camera {origin, target}
    features: np.ndarray  # [V, P, C] float32 (P = 49 [+ fine grid])
    cell: float
    index: dict  # (scene id, ix, iz) -> view row; ego views: (scene id, ix, iz, heading bin)

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[-1])

    @property
    def ego(self) -> bool:
        return (self.key.get("render_opts") or {}).get("view", "corner") == "ego"

    def view_of(self, scene_ids, xz, headings=None) -> np.ndarray:
        """View rows [B] for scenes (ids) [B] at world points [B, 2] (and, for ego views, headings [B]);
        CacheError for a cell without a view."""
        cells = np.floor(np.asarray(xz, np.float64) / self.cell).astype(np.int64)
        if self.ego and headings is None:
            raise ValueError("ego views are looked up by position and heading: pass headings")
        bins = heading_bin(headings) if self.ego else np.zeros(len(cells), np.int64)
        out = np.empty(len(cells), np.int64)
        for n, (sid, (ix, iz), hb) in enumerate(zip(scene_ids, cells, bins)):
            key = (sid, int(ix), int(iz), int(hb)) if self.ego else (sid, int(ix), int(iz))
            try:
                out[n] = self.index[key]
            except KeyError:
                msg = f"no BEV view for scene {sid!r} at cell {key[1:]}; re-run `scemos data prepare`"
                raise CacheError(msg) from None
        return out

    def camera_yaw(self, rows) -> np.ndarray:
        """Yaw [B] (radians about +y, DESIGN.md heading convention) of each view's camera: its forward axis, or
        for an ego view the body heading it is turned to."""
        yaw = np.empty(len(rows))
        for n, r in enumerate(np.asarray(rows)):
            v = self.views[int(r)]
            if "yaw" in v:
                yaw[n] = v["yaw"]
            else:  # caches written before the yaw was recorded: corner cameras
                d = np.asarray(v["camera"]["target"]) - np.asarray(v["camera"]["origin"])
                yaw[n] = np.arctan2(d[0], d[2])
        return yaw


def visited_cells(ds: Dataset, cell: float = VIEW_CELL, ego: bool = False) -> list[tuple]:
    """Every (scene, ix, iz) the pelvis of any frame occupies -- with ``ego``, every (scene, ix, iz, heading
    bin) -- sorted (the views to render)."""
    from scemos_jax.motion import heading_of_rot6d
    from scemos_jax.rotations import quat_to_rot6d

    out = set()
    for s in ds.sequences:
        root = np.asarray(ds.translation[s.offset : s.offset + s.length])[:, [0, 2]]
        keys = np.floor(root / cell).astype(np.int64)
        if ego:
            q = np.asarray(ds.rotations[s.offset : s.offset + s.length, 0])
            keys = np.concatenate([keys, heading_bin(heading_of_rot6d(quat_to_rot6d(q)))[:, None]], axis=1)
        out.update((s.scene, *map(int, k)) for k in np.unique(keys, axis=0))
    return sorted(out)


def view_cache_dir(ds: Dataset, encoder, render_id: str, cell: float) -> Path:
    return ds.root / "cache" / "views" / _key({"encoder": encoder.id, "render": render_id, "cell": cell})


def prepare_views(
    ds: Dataset, encoder, *, cell: float = VIEW_CELL, render_opts: dict | None = None, progress: bool = True
) -> ViewCache:
    """Renders the BEV of every visited cell and encodes it; resumable chunk by chunk."""
    from scemos_jax.scene import bev
    from scemos_jax.scene.mesh import load_scene_mesh

    render_opts = dict(render_opts or {})
    render_id = bev.bev_settings_id(**render_opts)
    folder = view_cache_dir(ds, encoder, render_id, cell)
    key = {"encoder": encoder.id, "render": render_id, "cell": cell, "render_opts": render_opts}
    if (folder / "key.json").exists():
        return load_view_cache(ds, encoder.id, render_id, cell)
    ego = render_opts.get("view", "corner") == "ego"
    cells = visited_cells(ds, cell, ego)
    chunks = folder / "chunks"
    meshes: dict[str, object] = {}
    bar = tqdm(total=len(cells), desc="BEV views", unit="view", disable=not progress)
    for c0 in range(0, len(cells), CHUNK):
        part = chunks / f"{c0 // CHUNK:05d}.npz"
        if part.exists():
            bar.update(min(CHUNK, len(cells) - c0))
            continue
        images, cams = [], []
        for sid, ix, iz, *hb in cells[c0 : c0 + CHUNK]:
            if sid not in meshes:
                meshes = {sid: load_scene_mesh(ds.scene_mesh_path(sid))}  # one scene at a time (cells are sorted)
            mesh, meta = meshes[sid], ds.scene_meta(sid)
            at = ((ix + 0.5) * cell, (iz + 0.5) * cell)
            cam = bev.view_camera(mesh, meta, at, float(bin_heading(hb[0])) if hb else None, **render_opts)
            img = bev.render_bev(mesh, meta, at, camera=cam, **render_opts)
            images.append(img)
            cams.append(np.concatenate([cam.origin, cam.target, [bev.camera_yaw(cam)]]))
            if not (folder / "images" / f"{sid}.png").exists():
                _save_png(folder / "images" / f"{sid}.png", img)
            bar.update(1)
        feats = encoder.encode(np.stack(images)).astype(np.float32)
        write_npz(part, features=feats, cameras=np.stack(cams))
    bar.close()
    feats, cams = [], []
    for c0 in range(0, len(cells), CHUNK):
        with np.load(chunks / f"{c0 // CHUNK:05d}.npz") as z:
            feats.append(z["features"])
            cams.append(z["cameras"])
    features = np.concatenate(feats) if feats else np.zeros((0, encoder.num_patches, encoder.feature_dim), np.float32)
    cameras = np.concatenate(cams) if cams else np.zeros((0, 7))
    views = [
        {"scene": c[0], "ix": c[1], "iz": c[2], **({"hb": c[3]} if ego else {}), "x": (c[1] + 0.5) * cell,
         "z": (c[2] + 0.5) * cell, "yaw": float(cameras[n, 6]),
         "camera": {"origin": cameras[n, :3].tolist(), "target": cameras[n, 3:6].tolist()}}
        for n, c in enumerate(cells)
    ]  # fmt: skip
    write_npy(folder / "features.npy", features)
    write_json(folder / "views.json", views)
    write_json(folder / "key.json", key)  # last: marks the folder complete
    for p in chunks.glob("*.npz"):
        p.unlink()
    chunks.rmdir()
    return _view_cache(key, views, features, cell)


def _view_cache(key, views, features, cell) -> ViewCache:
    index = {(v["scene"], v["ix"], v["iz"], *([v["hb"]] if "hb" in v else [])): n for n, v in enumerate(views)}
    return ViewCache(key, views, features, cell, index)


def load_view_cache(ds: Dataset, encoder_id: str, render_id: str, cell: float = VIEW_CELL) -> ViewCache:
    folder = ds.root / "cache" / "views" / _key({"encoder": encoder_id, "render": render_id, "cell": cell})
    if not (folder / "key.json").exists():
        raise CacheError(
            f"{folder}: no BEV features for image encoder {encoder_id!r} and render {render_id!r}; "
            f"run `scemos data prepare {ds.root}` with the same encoder and render settings"
        )
    key = json.loads((folder / "key.json").read_text())
    views = json.loads((folder / "views.json").read_text())
    features = np.load(folder / "features.npy")
    if len(views) != len(features):
        raise CacheError(f"{folder}: {len(views)} views but {len(features)} feature rows")
    return _view_cache(key, views, features, float(key["cell"]))


def find_view_cache(ds: Dataset, encoder_id: str | None = None, view: str | None = None) -> ViewCache:
    """The one complete view cache of ``ds`` (optionally for ``encoder_id`` and the BEV ``view``, "corner" or
    "ego"); CacheError if none or several."""
    base = ds.root / "cache" / "views"
    found = []
    for p in sorted(base.glob("*/key.json")) if base.exists() else []:
        k = json.loads(p.read_text())
        if (encoder_id is None or k["encoder"] == encoder_id) and (
            view is None or (k.get("render_opts") or {}).get("view", "corner") == view
        ):
            found.append(k)
    if len(found) != 1:
        what = "".join(f" {w}" for w in (encoder_id and f"for {encoder_id!r}", view and f"with the {view} view") if w)
        raise CacheError(
            f"{base}: expected one prepared view cache{what}, found {len(found)}; run `scemos data prepare "
            f"{ds.root}` (or name the encoder and the view: features.image_encoder, features.view)"
        )
    k = found[0]
    return load_view_cache(ds, k["encoder"], k["render"], k["cell"])


def find_text_cache(ds: Dataset, encoder_id: str | None = None) -> TextCache:
    base = ds.root / "cache" / "text"
    found = []
    for p in sorted(base.glob("*/key.json")) if base.exists() else []:
        k = json.loads(p.read_text())
        if (encoder_id is None or k["encoder"] == encoder_id) and k["texts"] == list(ds.texts):
            found.append((k["encoder"], p.parent))
    if len(found) != 1:
        raise CacheError(f"{base}: expected one prepared text cache, found {len(found)}; run `scemos data prepare`")
    return load_text_cache(ds, found[0][0], found[0][1])


def _save_png(path: Path, img: np.ndarray) -> None:
    from PIL import Image

    from scemos_jax.fileio import atomic_path

    with atomic_path(path, ".png") as tmp:
        Image.fromarray(img).save(tmp, format="PNG")


# ----------------------------------------------------------------------------------------------- prepare


def prepare(
    ds: Dataset,
    *,
    image_encoder=None,
    text_encoder=None,
    cell: float = VIEW_CELL,
    render_opts: dict | None = None,
    raster_cell: float | None = None,
    progress: bool = True,
) -> dict:
    """Height rasters, BEV view features and text features of a dataset (each skipped when cached)."""
    from scemos_jax.features.encoders import make_image_encoder, make_text_encoder
    from scemos_jax.scene.raster import DEFAULT_CELL, dataset_rasters

    rasters = dataset_rasters(
        ds, raster_cell or DEFAULT_CELL, cache_dir=ds.root / "cache" / "rasters", progress=progress
    )
    image_encoder = image_encoder or make_image_encoder(None)
    text_encoder = text_encoder or make_text_encoder(None)
    text = prepare_text(ds, text_encoder, progress=progress)
    views = prepare_views(ds, image_encoder, cell=cell, render_opts=render_opts, progress=progress)
    return {
        "rasters": len(rasters),
        "texts": len(text.pooled),
        "text_encoder": text.encoder_id,
        "views": len(views.views),
        "image_encoder": views.key["encoder"],
        "render": views.key["render"],
    }
