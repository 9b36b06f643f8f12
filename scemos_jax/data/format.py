"""The one on-disk dataset format, written by every source (TRUMANS importer, synthetic world).

Layout of a dataset folder (``FORMAT_VERSION`` = 2)::

    dataset.json            index: version, name, source, fps, joints, scenes, sequences with texts, stats
    arrays/translation.npy  [F, 3]     float32  pelvis (root joint) world position, metres, y up
    arrays/rotations.npy    [F, J, 4]  float32  local joint rotations as unit quaternions (w, x, y, z);
                                                joint 0 is the global pelvis orientation
    arrays/positions.npy    [F, J, 3]  float32  world joint positions (metres)
    arrays/contacts.npy     [F, 4]     uint8    foot contacts (left ankle, right ankle, left foot, right foot)
    scenes/<id>.json        scene metadata (scemos_jax.scene.meta), naming its mesh file beside it
    scenes/<id>.ply|obj     scene mesh
    stats.npz               mean, std [268]: feature normalisation statistics of the train split's windows

All sequences are concatenated along F at 20 fps; ``dataset.json`` gives each one's ``offset`` and ``length``,
its scene and split, and its text annotations over frame ranges (end exclusive, frames of that sequence)::

    {"start": 40, "end": 130, "text": "walk to the red chair", "target": "chair_0", "interaction": "walk_to"}

``target`` (optional, null when absent) names the object of the sequence's scene the annotated action goes to
or acts on (an ``objects[].name`` of its scene metadata, whose footprint box locates it); ``interaction``
(optional) is the kind of action, one of :data:`INTERACTIONS`. The synthetic world fills both; the TRUMANS
importer leaves them absent. Version 1 folders (annotations ``[start, end, text]``, no targets) are still read.
The arrays are memory-mapped on read. The whole folder is written under a temporary name
and renamed when complete; reading validates every field and names the file and field of any error.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from scemos_jax import fileio
from scemos_jax.data.errors import DatasetError
from scemos_jax.data.windows import compute_normalizer, window_index
from scemos_jax.motion import FEATURE_DIM, FPS, Normalizer
from scemos_jax.scene.meta import SceneMeta, SceneMetaError, load_scene_meta
from scemos_jax.skeleton import JOINT_NAMES, NUM_JOINTS

FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)  # version 1: annotations are [start, end, text] lists without targets
SPLITS = ("train", "val", "test")
STATS_WINDOW = 80  # stats are computed over train windows of this length ...
STATS_STRIDE = 20  # ... taken at this stride
ARRAYS = {
    "translation": ((3,), np.float32),
    "rotations": ((NUM_JOINTS, 4), np.float32),
    "positions": ((NUM_JOINTS, 3), np.float32),
    "contacts": ((4,), np.uint8),
}


# The kinds of action an annotation may name (``interaction``); the text templates' kinds plus reaching.
INTERACTIONS = ("walk_to", "walk", "walk_fast", "walk_slow", "turn", "sit", "sit_idle", "stand_up", "step_up",
                "step_down", "idle", "lie", "reach")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class TextSpan:
    start: int  # first frame (in the sequence)
    end: int  # one past the last frame
    text: str
    target: str | None = None  # name of the scene object the action goes to / acts on
    interaction: str | None = None  # one of INTERACTIONS

    def to_json(self) -> dict:
        return {"start": self.start, "end": self.end, "text": self.text, "target": self.target,
                "interaction": self.interaction}  # fmt: skip


def _span(entry) -> TextSpan:
    """A TextSpan of a validated annotation: a v2 dict or a v1 ``[start, end, text]`` list."""
    if isinstance(entry, dict):
        return TextSpan(int(entry["start"]), int(entry["end"]), str(entry["text"]), entry.get("target"),
                        entry.get("interaction"))  # fmt: skip
    a, b, t = entry
    return TextSpan(int(a), int(b), str(t))


@dataclasses.dataclass(frozen=True)
class SequenceInfo:
    id: str
    scene: str
    split: str
    offset: int  # first frame in the concatenated arrays
    length: int
    texts: tuple[TextSpan, ...] = ()


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    id: str
    split: str
    meta_file: str  # relative to the dataset folder


class Dataset:
    """A validated dataset folder. Arrays are memory-mapped NumPy arrays over all frames."""

    def __init__(self, root: Path, index: dict, arrays: dict[str, np.ndarray], normalizer: Normalizer | None):
        self.root = root
        self.index = index
        self.name: str = index["name"]
        self.source: str = index["source"]
        self.fps: int = index["fps"]
        self.info: dict = index.get("info", {})
        self.scenes: tuple[SceneInfo, ...] = tuple(SceneInfo(**s) for s in index["scenes"])
        self.sequences: tuple[SequenceInfo, ...] = tuple(
            SequenceInfo(
                id=s["id"], scene=s["scene"], split=s["split"], offset=s["offset"], length=s["length"],
                texts=tuple(_span(t) for t in s["texts"]),
            )
            for s in index["sequences"]
        )  # fmt: skip
        self.translation = arrays["translation"]
        self.rotations = arrays["rotations"]
        self.positions = arrays["positions"]
        self.contacts = arrays["contacts"]
        self._normalizer = normalizer
        self.scene_ids: tuple[str, ...] = tuple(s.id for s in self.scenes)
        self.scene_index = {s: i for i, s in enumerate(self.scene_ids)}
        # Distinct texts, sorted: a window's text is an int into this table (jit-friendly batches).
        self.texts: tuple[str, ...] = tuple(sorted({t.text for s in self.sequences for t in s.texts}))
        self.text_index = {t: i for i, t in enumerate(self.texts)}
        self._meta_cache: dict[str, SceneMeta] = {}

    @property
    def num_frames(self) -> int:
        return int(self.translation.shape[0])

    @property
    def normalizer(self) -> Normalizer:
        if self._normalizer is None:
            raise DatasetError(f"{self.root / 'stats.npz'}: normalisation statistics are missing")
        return self._normalizer

    def split_sequences(self, split: str) -> list[int]:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
        return [i for i, s in enumerate(self.sequences) if s.split == split]

    def sequence_arrays(self, i: int) -> dict[str, np.ndarray]:
        s = self.sequences[i]
        sl = slice(s.offset, s.offset + s.length)
        return {k: np.asarray(getattr(self, k)[sl]) for k in ARRAYS}

    def scene_info(self, scene_id: str) -> SceneInfo:
        try:
            return self.scenes[self.scene_index[scene_id]]
        except KeyError:
            raise KeyError(f"{self.root}: no scene {scene_id!r} (have {len(self.scenes)} scenes)") from None

    def scene_meta(self, scene_id: str) -> SceneMeta:
        if scene_id not in self._meta_cache:
            self._meta_cache[scene_id] = load_scene_meta(self.root / self.scene_info(scene_id).meta_file)
        return self._meta_cache[scene_id]

    def scene_mesh_path(self, scene_id: str) -> Path:
        meta_path = self.root / self.scene_info(scene_id).meta_file
        return meta_path.parent / self.scene_meta(scene_id).mesh


# ----------------------------------------------------------------------------------------------- reading


def _req(d: dict, key: str, kind, where: str, src: Path):
    if not isinstance(d, dict) or key not in d:
        raise DatasetError(f"{src}: missing field '{where}{key}'")
    v = d[key]
    if kind is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    else:
        ok = isinstance(v, kind)
    if not ok:
        raise DatasetError(f"{src}: field '{where}{key}' must be {kind.__name__}, got {type(v).__name__}")
    return v


def _validate_index(index: dict, src: Path) -> None:
    version = _req(index, "format_version", int, "", src)
    if version not in READ_VERSIONS:
        raise DatasetError(f"{src}: field 'format_version' is {version}; this code reads versions {READ_VERSIONS}")
    for key, kind in (("name", str), ("source", str), ("fps", int), ("num_frames", int), ("joint_names", list)):
        _req(index, key, kind, "", src)
    if index["fps"] != FPS:
        raise DatasetError(f"{src}: field 'fps' is {index['fps']}; motion must be stored at {FPS} fps")
    if tuple(index["joint_names"]) != JOINT_NAMES:
        raise DatasetError(f"{src}: field 'joint_names' does not match the 22 SMPL-X body joints")
    scene_ids = set()
    for i, s in enumerate(_req(index, "scenes", list, "", src)):
        w = f"scenes[{i}]."
        sid = _req(s, "id", str, w, src)
        if sid in scene_ids:
            raise DatasetError(f"{src}: field '{w}id' repeats scene id {sid!r}")
        scene_ids.add(sid)
        if _req(s, "split", str, w, src) not in SPLITS:
            raise DatasetError(f"{src}: field '{w}split' is {s['split']!r}; expected one of {SPLITS}")
        _req(s, "meta_file", str, w, src)
    total = index["num_frames"]
    end = 0
    seq_ids = set()
    for i, s in enumerate(_req(index, "sequences", list, "", src)):
        w = f"sequences[{i}]."
        sid = _req(s, "id", str, w, src)
        if sid in seq_ids:
            raise DatasetError(f"{src}: field '{w}id' repeats sequence id {sid!r}")
        seq_ids.add(sid)
        if _req(s, "scene", str, w, src) not in scene_ids:
            raise DatasetError(f"{src}: field '{w}scene' names unknown scene {s['scene']!r}")
        if _req(s, "split", str, w, src) not in SPLITS:
            raise DatasetError(f"{src}: field '{w}split' is {s['split']!r}; expected one of {SPLITS}")
        off, length = _req(s, "offset", int, w, src), _req(s, "length", int, w, src)
        if off != end or length < 1:
            raise DatasetError(
                f"{src}: field '{w}offset'/'length' ({off}, {length}) must continue the previous sequence at {end}"
            )
        end = off + length
        for k, t in enumerate(_req(s, "texts", list, w, src)):
            _validate_annotation(t, version, f"{w}texts[{k}]", length, src)
    if end != total:
        raise DatasetError(f"{src}: sequences cover {end} frames but field 'num_frames' is {total}")


def _validate_annotation(t, version: int, tw: str, length: int, src: Path) -> None:
    """One text annotation: a v2 dict ``{start, end, text[, target, interaction]}`` or a v1 list."""
    if version == 1:
        if (
            not isinstance(t, list)
            or len(t) != 3
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in t[:2])
            or not isinstance(t[2], str)
        ):
            raise DatasetError(f"{src}: field '{tw}' must be [start, end, text] (format version 1)")
        a, b, text = t
    else:
        if not isinstance(t, dict):
            raise DatasetError(f"{src}: field '{tw}' must be an object {{start, end, text, target, interaction}}")
        a, b, text = (_req(t, k, kind, f"{tw}.", src) for k, kind in (("start", int), ("end", int), ("text", str)))
        extra = sorted(set(t) - {"start", "end", "text", "target", "interaction"})
        if extra:
            raise DatasetError(f"{src}: field '{tw}' has unknown keys {extra}")
        for key in ("target", "interaction"):
            v = t.get(key)
            if v is not None and (not isinstance(v, str) or not v):
                raise DatasetError(f"{src}: field '{tw}.{key}' must be a non-empty string or null")
        if t.get("interaction") is not None and t["interaction"] not in INTERACTIONS:
            raise DatasetError(
                f"{src}: field '{tw}.interaction' is {t['interaction']!r}; expected one of {INTERACTIONS}"
            )
    if not 0 <= a < b <= length:
        raise DatasetError(f"{src}: field '{tw}' frame range [{a}, {b}) is outside [0, {length})")
    if not text.strip():
        raise DatasetError(f"{src}: field '{tw}' has an empty text")


def load_dataset(path: str | Path, *, require_stats: bool = True, check_values: bool = True) -> Dataset:
    """Opens and validates a dataset folder (arrays memory-mapped)."""
    root = Path(path)
    src = root / "dataset.json"
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder not found")
    try:
        index = json.loads(src.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{src}: not found; is {root} a scemos dataset folder?") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{src}: not valid JSON ({e})") from None
    _validate_index(index, src)
    total = index["num_frames"]
    arrays = {}
    for name, (shape, dtype) in ARRAYS.items():
        f = root / "arrays" / f"{name}.npy"
        try:
            a = np.load(f, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise DatasetError(f"{f}: array file missing") from None
        except ValueError as e:
            raise DatasetError(f"{f}: not a readable .npy array ({e})") from None
        if a.dtype != dtype or a.shape != (total, *shape):
            raise DatasetError(f"{f}: expected {dtype.__name__} {(total, *shape)}, found {a.dtype} {a.shape}")
        if check_values and a.dtype.kind == "f" and not np.isfinite(a).all():
            bad = int(np.argwhere(~np.isfinite(a).reshape(total, -1).all(1))[0, 0])
            raise DatasetError(f"{f}: non-finite values (first at frame {bad})")
        arrays[name] = a
    if check_values and total:
        err = np.abs(arrays["translation"] - arrays["positions"][:, 0]).max()
        if err > 1e-3:
            raise DatasetError(f"{root / 'arrays'}: translation differs from the pelvis position by {err:.4f} m")
        if arrays["contacts"].max() > 1:
            raise DatasetError(f"{root / 'arrays' / 'contacts.npy'}: contacts must be 0 or 1")
    normalizer = None
    stats = root / "stats.npz"
    if stats.exists():
        try:
            with np.load(stats, allow_pickle=False) as z:
                mean, std = z["mean"], z["std"]
        except (ValueError, KeyError, OSError) as e:
            raise DatasetError(f"{stats}: unreadable statistics ({e})") from None
        if mean.shape != (FEATURE_DIM,) or std.shape != (FEATURE_DIM,) or not (std > 0).all():
            raise DatasetError(f"{stats}: fields 'mean'/'std' must be [{FEATURE_DIM}] with std > 0")
        normalizer = Normalizer(mean.astype(np.float32), std.astype(np.float32))
    elif require_stats:
        raise DatasetError(f"{stats}: normalisation statistics are missing")
    ds = Dataset(root, index, arrays, normalizer)
    for s in ds.scenes:
        meta_path = root / s.meta_file
        try:
            meta = ds.scene_meta(s.id)
        except SceneMetaError as e:
            raise DatasetError(str(e)) from None
        if meta.id != s.id:
            raise DatasetError(f"{meta_path}: field 'id' is {meta.id!r} but dataset.json lists it as {s.id!r}")
        if not (meta_path.parent / meta.mesh).exists():
            raise DatasetError(f"{meta_path}: field 'mesh' names {meta.mesh!r}, which does not exist")
    for i, seq in enumerate(ds.sequences):
        names = {o.name for o in ds.scene_meta(seq.scene).objects}
        for k, t in enumerate(seq.texts):
            if t.target is not None and t.target not in names:
                raise DatasetError(
                    f"{src}: field 'sequences[{i}].texts[{k}].target' names {t.target!r}, which is not an object of "
                    f"scene {seq.scene!r} ({root / ds.scene_info(seq.scene).meta_file})"
                )
    return ds


# ----------------------------------------------------------------------------------------------- writing


@dataclasses.dataclass
class _PendingSequence:
    info: dict
    arrays: dict[str, np.ndarray]


def _as_span(t) -> TextSpan:
    if isinstance(t, TextSpan):
        return t
    a, b, text, *rest = t
    return TextSpan(int(a), int(b), str(text), *(None if v is None else str(v) for v in rest))


class DatasetWriter:
    """Collects scenes and sequences, then writes a complete dataset folder atomically.

    >>> w = DatasetWriter("out/world", name="world", source="synthetic")
    >>> w.add_scene(meta, mesh_file, split="train")
    >>> w.add_sequence("seq0", scene="room_0", split="train", positions=..., rotations=..., contacts=...)
    >>> w.finish()   # computes train statistics, validates, renames into place
    """

    def __init__(self, path: str | Path, *, name: str, source: str, overwrite: bool = False, info: dict | None = None):
        self.path = Path(path)
        self.name, self.source, self.overwrite = name, source, overwrite
        self.info = dict(info or {})
        self._scenes: list[tuple[dict, SceneMeta, Path | bytes, str]] = []
        self._seqs: list[_PendingSequence] = []

    def add_scene(self, meta: SceneMeta, mesh: Path | bytes, split: str, mesh_suffix: str = ".ply") -> None:
        """Adds a scene. ``mesh`` is a mesh file to copy, or the encoded bytes of one (``mesh_suffix``)."""
        if split not in SPLITS:
            raise ValueError(f"scene {meta.id}: split {split!r} is not one of {SPLITS}")
        suffix = Path(mesh).suffix if isinstance(mesh, Path) else mesh_suffix
        entry = {"id": meta.id, "split": split, "meta_file": f"scenes/{meta.id}.json"}
        meta = dataclasses.replace(meta, mesh=f"{meta.id}{suffix}")
        self._scenes.append((entry, meta, mesh, suffix))

    def add_sequence(
        self,
        seq_id: str,
        *,
        scene: str,
        split: str,
        positions: np.ndarray,
        rotations: np.ndarray,
        contacts: np.ndarray,
        texts: Sequence[TextSpan | tuple] = (),
    ) -> None:
        """Adds a sequence at 20 fps: world positions [T, J, 3], local quaternions [T, J, 4], contacts [T, 4].

        ``texts``: TextSpans or tuples ``(start, end, text[, target[, interaction]])``."""
        t = positions.shape[0]
        checks = {
            "positions": (positions, (t, NUM_JOINTS, 3)),
            "rotations": (rotations, (t, NUM_JOINTS, 4)),
            "contacts": (contacts, (t, 4)),
        }
        for k, (a, shape) in checks.items():
            if a.shape != shape:
                raise ValueError(f"sequence {seq_id}: {k} has shape {a.shape}, expected {shape}")
        arrays = {
            "translation": np.asarray(positions[:, 0], np.float32),
            "rotations": np.asarray(rotations, np.float32),
            "positions": np.asarray(positions, np.float32),
            "contacts": np.asarray(contacts).astype(np.uint8),
        }
        info = {
            "id": seq_id,
            "scene": scene,
            "split": split,
            "length": t,
            "texts": [_as_span(t).to_json() for t in texts],
        }
        self._seqs.append(_PendingSequence(info, arrays))

    def finish(self, progress: bool = False) -> Dataset:
        offset = 0
        seqs = []
        for p in self._seqs:
            seqs.append({**p.info, "offset": offset})
            offset += p.info["length"]
        index = {
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "source": self.source,
            "fps": FPS,
            "num_frames": offset,
            "joint_names": list(JOINT_NAMES),
            "stats": {"window": STATS_WINDOW, "stride": STATS_STRIDE, "split": "train"},
            "info": self.info,
            "scenes": [e for e, *_ in self._scenes],
            "sequences": seqs,
        }
        with fileio.atomic_dir(self.path, overwrite=self.overwrite) as tmp:
            (tmp / "scenes").mkdir()
            for _, meta, mesh, suffix in self._scenes:
                target = tmp / "scenes" / f"{meta.id}{suffix}"
                if isinstance(mesh, bytes):
                    target.write_bytes(mesh)
                else:
                    shutil.copyfile(mesh, target)
                fileio.write_json(tmp / "scenes" / f"{meta.id}.json", meta.to_json())
            (tmp / "arrays").mkdir()
            for name, (shape, dtype) in ARRAYS.items():
                parts = [p.arrays[name] for p in self._seqs]
                arr = np.concatenate(parts, axis=0) if parts else np.zeros((0, *shape), dtype)
                np.save(tmp / "arrays" / f"{name}.npy", arr.astype(dtype), allow_pickle=False)
            fileio.write_json(tmp / "dataset.json", index)
            ds = load_dataset(tmp, require_stats=False)
            norm = compute_normalizer(ds, STATS_WINDOW, STATS_STRIDE, progress=progress)
            fileio.write_npz(tmp / "stats.npz", mean=norm.mean, std=norm.std)
        return load_dataset(self.path)


def dataset_summary(ds: Dataset, window: int = 80, stride: int = 20) -> dict[str, dict]:
    """Per split: sequences, frames, hours, windows (of ``window`` frames at ``stride``), scenes, texts."""
    out = {}
    for split in SPLITS:
        idx = ds.split_sequences(split)
        frames = sum(ds.sequences[i].length for i in idx)
        out[split] = {
            "sequences": len(idx),
            "frames": frames,
            "hours": round(frames / ds.fps / 3600.0, 4),
            "windows": int(window_index(ds, split, window, stride).shape[0]),
            "scenes": len({ds.sequences[i].scene for i in idx}),
            "texts": sum(len(ds.sequences[i].texts) for i in idx),
            "distinct_texts": len({t.text for i in idx for t in ds.sequences[i].texts}),
        }
    return out


def summary_text(ds: Dataset, window: int = 80, stride: int = 20) -> str:
    """What ``scemos data info`` prints: the dataset's source and format, and :func:`dataset_summary` per split."""
    summary = dataset_summary(ds, window=window, stride=stride)
    cols = ["sequences", "frames", "hours", "windows", "scenes", "texts", "distinct_texts"]
    lines = [
        f"dataset {ds.name!r} (source: {ds.source}, format v{ds.index['format_version']}, {ds.fps} fps) at {ds.root}",
        f"windows: {window} frames at stride {stride}",
        f"{'split':<6}" + "".join(f"{c:>15}" for c in cols),
    ]
    for split, row in summary.items():
        lines.append(f"{split:<6}" + "".join(f"{row[c]:>15}" for c in cols))
    total = {c: sum(r[c] for r in summary.values()) for c in cols if c != "distinct_texts"}
    totals = "".join(f"{round(total[c], 4):>15}" for c in cols if c in total)
    lines.append(f"{'all':<6}{totals}{len(ds.texts):>15}")
    return "\n".join(lines)
