"""TRUMANS importer: the released per-frame arrays + Action texts + scene meshes -> the scemos dataset format.

Input layout (the TRUMANS release, y up, metres)::

    human_pose.npy    [N, 63]     SMPL-X body_pose: axis-angle of the 21 non-root body joints (joints 1..21)
    human_orient.npy  [N, 3]      SMPL-X global_orient (axis-angle, radians)
    human_transl.npy  [N, 3]      SMPL-X transl (metres)
    human_joints.npy  [N, K, 3]   joint positions, K >= 22; the first 22 are the SMPL-X body joints (optional)
    seg_name.npy      [N]         motion segment name of each frame
    frame_id.npy      [N]         frame number within that segment (source frame rate)
    scene_list.npy    [S]         scene names; Scene_mesh/<name>.obj is the scene mesh
    scene_flag.npy    [N]         index into scene_list of each frame
    bad_frames.npy    [B]         indices (rows of the arrays above) of frames with erroneous MoCap data
    object_list/flag/mat.npy      interactable objects (only summarised in the report)
    Action/<seg>.txt              lines "start end text" (frame numbers of the segment, source frame rate)
    Scene_mesh/<scene>.obj        scene meshes;  Scene/ occupancy grids (not used)

Conventions this importer fixes (the release does not document them; each is also recorded in the output's
``dataset.json`` ``info``):

- Source frame rate: ``source_fps`` (default 30, the rate of the released renders); output is 20 fps.
- Continuous runs: a new run starts where ``seg_name`` changes, ``frame_id`` is not the previous plus one (a gap),
  the scene changes, or after a dropped frame. Bad frames (``bad_frames.npy``) and frames with non-finite
  values are dropped. Runs shorter than ``min_seconds`` after resampling are skipped.
- Resampling: output frame k of a run is at source time ``k / 20`` s after the run's first frame; positions are
  interpolated linearly, rotations by quaternion slerp.
- Rotations: joint 0 from ``human_orient``, joints 1..21 from ``human_pose`` (the SMPL-X body-pose order is the
  skeleton's joints 1..21). Positions: ``human_joints[:, :22]``; if that file is absent, forward kinematics with
  ``skeleton.REST_OFFSETS`` rooted at ``human_transl + SMPLX_PELVIS_REST`` (approximate: the neutral body, not
  the subject's shape) — the report says when this fallback was used.
- Texts: Action frame numbers are ``frame_id`` values; a line ``s e text`` covers source frames s..e, end
  inclusive by default (``text_end_inclusive``). Source frame f owns the time interval [f, f+1) / source_fps,
  so output frame k of a run starting at frame a is in the span when ``s <= a + k * source_fps / 20 < e + 1``;
  adjacent spans therefore stay adjacent at 20 fps. Spans are clipped to each run; empty ones are dropped.
  Annotated ranges need not cover the motion and augmented segments may repeat another segment's text: both
  are counted in the report, nothing is invented or merged.
- Scene number: the 1-based position of the scene in ``scene_list.npy`` (the release's ``scene_flag`` indexes
  that list). Scene names are never parsed for numbers, even where they contain digits. Official split:
  1-70 train, 71-80 val, 81-100 test; scenes numbered above 100 have no split and their sequences are skipped
  and counted.
- Contacts: ``motion.foot_contacts`` with, for each foot joint, the height of the highest scene surface below
  ``foot y + contact_ray_above`` (a ray cast straight down on the scene mesh); no hit means the floor, y = 0.

Anything that is wrong with the data (gaps, bad frames, missing Action files, malformed lines, missing or
unreadable meshes) is counted in the :class:`ImportReport` and skipped; a folder whose structure is wrong
(missing file, rows that disagree, wrong dtype) raises :class:`TrumansError` naming the file.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import trimesh
from tqdm.auto import tqdm

from scemos_jax import rotations as R
from scemos_jax.data.format import SPLITS, DatasetError, DatasetWriter
from scemos_jax.motion import FPS, foot_contacts
from scemos_jax.scene.meta import SceneMeta
from scemos_jax.skeleton import FOOT_JOINTS, NUM_JOINTS, forward_kinematics

# Pelvis joint of the SMPL-X neutral template (betas = 0) in the model frame, metres. SMPL-X rotates the body
# about this joint, so the pelvis world position is transl + this offset. Used only by the FK fallback.
SMPLX_PELVIS_REST = np.array([0.0031, -0.3514, 0.0120], np.float64)

# Official TRUMANS split by scene number (1-based, inclusive ranges).
SPLIT_RANGES = {"train": (1, 70), "val": (71, 80), "test": (81, 100)}

REQUIRED_FILES = (
    "human_pose.npy", "human_orient.npy", "human_transl.npy", "seg_name.npy", "frame_id.npy",
    "scene_list.npy", "scene_flag.npy", "bad_frames.npy",
)  # fmt: skip
ACTION_DIRS = ("Action", "Actions")  # the README's name first; some public tools use the plural
MESH_DIR = "Scene_mesh"
_EPS = 1e-9
_MAX_EXAMPLES = 10


class TrumansError(ValueError):
    """A TRUMANS folder that cannot be imported; the message names the file and the problem."""


# ----------------------------------------------------------------------------------------------- report


@dataclasses.dataclass
class ImportReport:
    """What an import read, dropped, skipped and wrote. Lists hold one readable entry per problem."""

    root: str = ""
    out: str = ""
    source_fps: float = 30.0
    frames_read: int = 0
    frames_dropped_bad: int = 0  # listed in bad_frames.npy
    frames_dropped_nonfinite: int = 0  # NaN/inf in pose, orient, transl or joints (and not already bad)
    segments: int = 0  # distinct seg_name values
    segments_not_starting_at_zero: int = 0  # first frame_id != 0: Action frame numbers are still frame_ids
    gaps_found: int = 0  # frame_id jumps inside a segment
    scene_changes_in_segment: int = 0
    runs: int = 0  # continuous runs found (before skipping)
    runs_skipped_short: int = 0
    runs_skipped_missing_mesh: int = 0
    runs_skipped_no_split: int = 0  # scene number above 100
    sequences_per_split: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    frames_per_split: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    scenes_per_split: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    action_dir: str = ""  # the Action folder used ("" if none)
    missing_action_files: list = dataclasses.field(default_factory=list)  # segment names
    malformed_text_lines: list = dataclasses.field(default_factory=list)  # "file:line: reason"
    missing_meshes: list = dataclasses.field(default_factory=list)  # "scene (number): reason"
    text_lines: int = 0  # well-formed Action lines
    texts_attached: int = 0  # spans attached to written sequences
    text_lines_unattached: int = 0  # well-formed lines that reached no written sequence
    frames_without_text: int = 0  # written frames covered by no span
    texts_shared_across_segments: int = 0  # distinct texts that appear in more than one segment's file
    fallback_used: bool = False
    positions_source: str = ""
    objects: str = ""
    warnings: list = dataclasses.field(default_factory=list)

    @property
    def sequences_written(self) -> int:
        return sum(self.sequences_per_split.values())

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def to_text(self) -> str:
        def examples(items: list) -> str:
            shown = "; ".join(str(x) for x in items[:_MAX_EXAMPLES])
            more = f"; ... {len(items) - _MAX_EXAMPLES} more" if len(items) > _MAX_EXAMPLES else ""
            return f" ({shown}{more})" if items else ""

        split = lambda d: ", ".join(f"{k} {d[k]}" for k in SPLITS)  # noqa: E731
        frames = sum(self.frames_per_split.values())
        lines = [
            f"TRUMANS import: {self.root} -> {self.out}",
            f"  source {self.source_fps:g} fps -> {FPS} fps; positions: {self.positions_source}"
            + ("  [FALLBACK]" if self.fallback_used else ""),
            f"  frames read                 {self.frames_read}",
            f"  frames dropped (bad)        {self.frames_dropped_bad}",
            f"  frames dropped (non-finite) {self.frames_dropped_nonfinite}",
            f"  segments                    {self.segments} ({self.segments_not_starting_at_zero} not starting "
            "at frame_id 0)",
            f"  gaps in frame_id            {self.gaps_found}",
            f"  scene changes in a segment  {self.scene_changes_in_segment}",
            f"  runs                        {self.runs}",
            f"  runs skipped (short)        {self.runs_skipped_short}",
            f"  runs skipped (no mesh)      {self.runs_skipped_missing_mesh}",
            f"  runs skipped (no split)     {self.runs_skipped_no_split}",
            f"  sequences written           {self.sequences_written}: {split(self.sequences_per_split)}",
            f"  frames written              {frames} ({frames / FPS / 3600:.3f} h): {split(self.frames_per_split)}",
            f"  scenes written              {split(self.scenes_per_split)}",
            f"  missing meshes              {len(self.missing_meshes)}{examples(self.missing_meshes)}",
            f"  Action folder               {self.action_dir or '(none found)'}",
            f"  missing Action files        {len(self.missing_action_files)}{examples(self.missing_action_files)}",
            f"  malformed text lines        {len(self.malformed_text_lines)}{examples(self.malformed_text_lines)}",
            f"  text lines                  {self.text_lines} ({self.text_lines_unattached} attached to no "
            "written sequence)",
            f"  texts attached              {self.texts_attached}",
            f"  frames without text         {self.frames_without_text}",
            f"  texts shared by segments    {self.texts_shared_across_segments}",
            f"  objects (ignored)           {self.objects}",
        ]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- numerics


def slerp(q0: np.ndarray, q1: np.ndarray, t) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (w, x, y, z) [..., 4] at fractions ``t`` [...].

    Takes the short arc (q1 is negated where q0 . q1 < 0); near-identical pairs fall back to normalised lerp.
    Returns unit quaternions [..., 4] (float64).
    """
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    t = np.asarray(t, np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    near = s < 1e-6
    safe = np.where(near, 1.0, s)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample_length(num_source: int, source_fps: float, fps: float = FPS) -> int:
    """Frames at ``fps`` of a run of ``num_source`` frames at ``source_fps`` (both ends inside the run)."""
    if num_source < 1:
        return 0
    return math.floor((num_source - 1) * fps / source_fps + _EPS) + 1


def _resample_weights(num_source: int, source_fps: float, fps: float = FPS):
    t = resample_length(num_source, source_fps, fps)
    u = np.arange(t, dtype=np.float64) * (source_fps / fps)  # output frames in source-frame units
    i0 = np.clip(np.floor(u + _EPS).astype(np.int64), 0, max(num_source - 2, 0))
    i1 = np.minimum(i0 + 1, num_source - 1)
    w = np.clip(u - i0, 0.0, 1.0)
    return i0, i1, w


def resample_positions(x: np.ndarray, source_fps: float, fps: float = FPS) -> np.ndarray:
    """Linear resampling of [T_src, ...] samples at ``source_fps`` to ``fps`` (output frame k at k / fps s)."""
    x = np.asarray(x, np.float64)
    i0, i1, w = _resample_weights(x.shape[0], source_fps, fps)
    w = w.reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] * (1.0 - w) + x[i1] * w


def resample_rotations(q: np.ndarray, source_fps: float, fps: float = FPS) -> np.ndarray:
    """Slerp resampling of unit quaternions [T_src, ..., 4] at ``source_fps`` to ``fps``."""
    q = np.asarray(q, np.float64)
    i0, i1, w = _resample_weights(q.shape[0], source_fps, fps)
    w = w.reshape((-1,) + (1,) * (q.ndim - 2))
    return slerp(q[i0], q[i1], w)


def support_heights(mesh: trimesh.Trimesh, points: np.ndarray, above: float = 0.25) -> np.ndarray:
    """Height (world y, metres) of the highest surface of ``mesh`` below ``points + above`` [..., 3] -> [...].

    Rays are cast straight down from ``above`` metres over each point (so a foot that sinks a little into a
    surface still finds it, while a table or seat more than ``above`` over the foot is not taken as support);
    points with no surface below them get 0 (the floor).
    """
    pts = np.asarray(points, np.float64)
    flat = pts.reshape(-1, 3)
    out = np.zeros(flat.shape[0], np.float64)
    if flat.shape[0] == 0:
        return out.reshape(pts.shape[:-1])
    origins = flat + np.array([0.0, above, 0.0])
    dirs = np.broadcast_to(np.array([0.0, -1.0, 0.0]), origins.shape)
    loc, ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    if len(ray):
        out[ray] = loc[:, 1]
    return out.reshape(pts.shape[:-1])


def scene_split(number: int) -> str | None:
    """The official split of TRUMANS scene ``number`` (1-based position in scene_list.npy), None above 100."""
    for split, (lo, hi) in SPLIT_RANGES.items():
        if lo <= number <= hi:
            return split
    return None


# ----------------------------------------------------------------------------------------------- texts


@dataclasses.dataclass(frozen=True)
class ActionLine:
    start: int  # first source frame (frame_id)
    end: int  # last source frame, as written in the file
    text: str
    line: int  # 1-based line number


def parse_action_file(path: Path, end_inclusive: bool = True) -> tuple[list[ActionLine], list[str]]:
    """Reads ``start end text`` lines (any whitespace between fields; blank lines skipped).

    Returns the well-formed lines and one ``"file:line: reason"`` entry per malformed line.
    """
    spans, bad = [], []
    try:
        content = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        return [], [f"{path}:0: unreadable ({e})"]
    for no, raw in enumerate(content.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        parts = line.split(maxsplit=2)
        if len(parts) < 3:
            bad.append(f"{path}:{no}: expected 'start end text', got {line!r}")
            continue
        try:
            s, e = int(parts[0]), int(parts[1])
        except ValueError:
            bad.append(f"{path}:{no}: start/end {parts[0]!r} {parts[1]!r} are not integers")
            continue
        text = " ".join(parts[2].split())
        if s < 0 or e < s or (e == s and not end_inclusive):
            bad.append(f"{path}:{no}: frame range {s}..{e} is empty or negative")
            continue
        spans.append(ActionLine(s, e, text, no))
    return spans, bad


def spans_for_run(
    lines: list[ActionLine], first_frame: int, length: int, source_fps: float, end_inclusive: bool = True,
    fps: float = FPS,
) -> list[tuple[int, int, str, int]]:  # fmt: skip
    """Action lines -> ``(start, end, text, line)`` frame ranges (end exclusive) of a run at ``fps``.

    The run starts at source frame ``first_frame`` and has ``length`` output frames; see the module docstring
    for the time convention. Ranges are clipped to the run; empty ones are dropped.
    """
    r = fps / source_fps
    out = []
    for a in lines:
        stop = a.end + 1 if end_inclusive else a.end
        k0 = max(0, math.ceil((a.start - first_frame) * r - _EPS))
        k1 = min(length, math.ceil((stop - first_frame) * r - _EPS))
        if k1 > k0:
            out.append((k0, k1, a.text, a.line))
    return out


# ----------------------------------------------------------------------------------------------- folder


def _load(root: Path, name: str, *, strings: bool = False, allow_pickle: bool = False) -> np.ndarray:
    f = root / name
    if not f.is_file():
        raise TrumansError(f"{f}: required file missing")
    try:
        if strings:
            return np.load(f, allow_pickle=allow_pickle)
        return np.load(f, mmap_mode="r", allow_pickle=False)
    except ValueError as e:
        hint = " (pass allow_pickle=True to read object arrays of names)" if "allow_pickle" in str(e) else ""
        raise TrumansError(f"{f}: not a readable .npy array ({e}){hint}") from None
    except OSError as e:
        raise TrumansError(f"{f}: not a readable .npy array ({e})") from None


def _names(a: np.ndarray, f: Path) -> np.ndarray:
    """A 1-D array of names as a numpy unicode array."""
    if a.ndim != 1:
        raise TrumansError(f"{f}: expected a 1-D array of names, found shape {a.shape}")
    if a.dtype.kind == "U":
        return a
    if a.dtype.kind == "S":
        return np.char.decode(a, "utf-8")
    if a.dtype.kind == "O" and all(isinstance(x, str | bytes) for x in a):
        return np.asarray([x.decode() if isinstance(x, bytes) else x for x in a], dtype=str)
    raise TrumansError(f"{f}: expected strings, found dtype {a.dtype}")


def _ints(a: np.ndarray, f: Path) -> np.ndarray:
    if a.dtype.kind in "iu":
        return np.asarray(a, np.int64)
    if a.dtype.kind == "f":
        v = np.asarray(a)
        if np.all(np.isfinite(v)) and np.all(v == np.round(v)):
            return v.astype(np.int64)
    raise TrumansError(f"{f}: expected integers, found dtype {a.dtype}")


def _nonfinite_rows(a: np.ndarray, chunk: int = 1 << 18) -> np.ndarray:
    bad = np.zeros(a.shape[0], bool)
    for i in range(0, a.shape[0], chunk):
        part = np.asarray(a[i : i + chunk]).reshape(min(chunk, a.shape[0] - i), -1)
        bad[i : i + chunk] = ~np.isfinite(part).all(axis=1)
    return bad


@dataclasses.dataclass
class _Folder:
    pose: np.ndarray  # [N, 63]
    orient: np.ndarray  # [N, 3]
    transl: np.ndarray  # [N, 3]
    joints: np.ndarray | None  # [N, K, 3]
    seg: np.ndarray  # [N] str
    frame_id: np.ndarray  # [N] int64
    scenes: np.ndarray  # [S] str
    scene_flag: np.ndarray  # [N] int64
    bad: np.ndarray  # [N] bool


def _read_folder(root: Path, allow_pickle: bool, report: ImportReport) -> _Folder:
    if not root.is_dir():
        raise TrumansError(f"{root}: TRUMANS folder not found")
    for name in REQUIRED_FILES:
        if not (root / name).is_file():
            raise TrumansError(f"{root / name}: required file missing (is {root} a TRUMANS release folder?)")
    if not (root / MESH_DIR).is_dir():
        raise TrumansError(f"{root / MESH_DIR}: scene mesh folder missing")

    def floats(name: str, tail: tuple[int, ...] | None):
        a = _load(root, name)
        if a.dtype.kind != "f":
            raise TrumansError(f"{root / name}: expected floating-point values, found dtype {a.dtype}")
        if tail is not None and (a.ndim != 1 + len(tail) or a.shape[1:] != tail):
            raise TrumansError(f"{root / name}: expected shape [N, {', '.join(map(str, tail))}], found {a.shape}")
        return a

    pose = floats("human_pose.npy", (63,))
    n = pose.shape[0]
    orient = floats("human_orient.npy", (3,))
    transl = floats("human_transl.npy", (3,))
    joints = None
    if (root / "human_joints.npy").is_file():
        joints = floats("human_joints.npy", None)
        if joints.ndim != 3 or joints.shape[2] != 3 or joints.shape[1] < NUM_JOINTS:
            raise TrumansError(
                f"{root / 'human_joints.npy'}: expected shape [N, K>={NUM_JOINTS}, 3], found {joints.shape}"
            )
    seg = _names(_load(root, "seg_name.npy", strings=True, allow_pickle=allow_pickle), root / "seg_name.npy")
    frame_id = _ints(_load(root, "frame_id.npy"), root / "frame_id.npy")
    scenes = _names(_load(root, "scene_list.npy", strings=True, allow_pickle=allow_pickle), root / "scene_list.npy")
    scene_flag = _ints(_load(root, "scene_flag.npy"), root / "scene_flag.npy")
    for name, a in (("frame_id.npy", frame_id), ("scene_flag.npy", scene_flag)):
        if a.ndim != 1:
            raise TrumansError(f"{root / name}: expected shape [N], found {a.shape}")
    per_frame = {
        "human_orient.npy": orient, "human_transl.npy": transl, "human_joints.npy": joints, "seg_name.npy": seg,
        "frame_id.npy": frame_id, "scene_flag.npy": scene_flag,
    }  # fmt: skip
    for name, a in per_frame.items():
        if a is not None and a.shape[0] != n:
            raise TrumansError(f"{root / name}: has {a.shape[0]} rows but human_pose.npy has {n} frames")
    if len(scenes) == 0:
        raise TrumansError(f"{root / 'scene_list.npy'}: no scene names")
    dup = [s for s, c in zip(*np.unique(scenes, return_counts=True)) if c > 1]
    if dup:
        raise TrumansError(f"{root / 'scene_list.npy'}: repeated scene names {dup[:5]}")
    if n and (scene_flag.min() < 0 or scene_flag.max() >= len(scenes)):
        raise TrumansError(
            f"{root / 'scene_flag.npy'}: values must index scene_list.npy (0..{len(scenes) - 1}), found "
            f"{scene_flag.min()}..{scene_flag.max()}"
        )
    bad_raw = _load(root, "bad_frames.npy")
    bad = np.zeros(n, bool)
    if bad_raw.dtype.kind == "b" and bad_raw.shape == (n,):
        bad = np.asarray(bad_raw, bool).copy()
    else:
        idx = _ints(bad_raw, root / "bad_frames.npy").reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise TrumansError(
                f"{root / 'bad_frames.npy'}: frame indices must be in 0..{n - 1}, found {idx.min()}..{idx.max()}"
            )
        bad[idx] = True
    report.frames_read = n
    report.frames_dropped_bad = int(bad.sum())
    nonfinite = np.zeros(n, bool)
    for a in (pose, orient, transl, joints[:, :NUM_JOINTS] if joints is not None else None):
        if a is not None:
            nonfinite |= _nonfinite_rows(a)
    nonfinite &= ~bad
    report.frames_dropped_nonfinite = int(nonfinite.sum())
    return _Folder(pose, orient, transl, joints, seg, frame_id, scenes, scene_flag, bad | nonfinite)


def _object_summary(root: Path, n: int, report: ImportReport) -> str:
    parts = []
    if (root / "object_list.npy").is_file():
        try:
            parts.append(f"object_list {len(np.load(root / 'object_list.npy', allow_pickle=False))} names")
        except (ValueError, OSError) as e:
            report.warnings.append(f"{root / 'object_list.npy'}: unreadable ({e})")
    f = root / "object_flag.npy"
    if f.is_file():
        try:
            flag = np.load(f, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as e:
            report.warnings.append(f"{f}: unreadable ({e})")
        else:
            if flag.shape[0] != n or flag.dtype.kind not in "iuf":
                report.warnings.append(f"{f}: shape {flag.shape} / dtype {flag.dtype} do not match {n} frames")
            else:
                with_obj = 0
                for i in range(0, n, 1 << 18):
                    part = np.asarray(flag[i : i + (1 << 18)]).reshape(min(1 << 18, n - i), -1)
                    with_obj += int((part >= 0).any(axis=1).sum())
                parts.append(f"object_flag: {with_obj} of {n} frames have an object")
    if (root / "object_mat.npy").is_file():
        parts.append("object_mat present")
    return ", ".join(parts) if parts else "no object files"


@dataclasses.dataclass
class _Run:
    start: int  # row range [start, stop) in the arrays
    stop: int
    seg: str
    index: int  # run number within its segment (counting all runs, kept or not)
    scene: int  # index into scene_list
    length: int  # output frames


def _find_runs(folder: _Folder, source_fps: float, report: ImportReport) -> list[_Run]:
    n = folder.seg.shape[0]
    if n == 0:
        return []
    seg, fid, sc = folder.seg, folder.frame_id, folder.scene_flag
    same_seg = seg[1:] == seg[:-1]
    consecutive = fid[1:] == fid[:-1] + 1
    same_scene = sc[1:] == sc[:-1]
    report.gaps_found = int((same_seg & ~consecutive).sum())
    report.scene_changes_in_segment = int((same_seg & ~same_scene).sum())
    block_starts = np.flatnonzero(np.concatenate([[True], ~same_seg]))
    block_min = np.minimum.reduceat(fid, block_starts)
    seg_min: dict[str, int] = {}
    for s, m in zip(seg[block_starts].tolist(), block_min.tolist()):
        seg_min[s] = min(m, seg_min.get(s, m))
    report.segments = len(seg_min)
    report.segments_not_starting_at_zero = sum(1 for m in seg_min.values() if m != 0)

    brk = np.ones(n, bool)
    brk[1:] = ~(same_seg & consecutive & same_scene)
    good = ~folder.bad
    starts = good.copy()
    starts[1:] &= brk[1:] | ~good[:-1]
    stops = np.flatnonzero(~good | brk)
    stops = np.concatenate([stops, [n]])
    runs, counter = [], defaultdict(int)
    for s in np.flatnonzero(starts).tolist():
        e = int(stops[np.searchsorted(stops, s, side="right")])
        name = str(seg[s])
        runs.append(_Run(s, e, name, counter[name], int(sc[s]), resample_length(e - s, source_fps)))
        counter[name] += 1
    report.runs = len(runs)
    return runs


def _segment_names(seg: np.ndarray) -> set[str]:
    if seg.shape[0] == 0:
        return set()
    firsts = np.flatnonzero(np.concatenate([[True], seg[1:] != seg[:-1]]))
    return set(seg[firsts].tolist())


def _scene_ids(names: np.ndarray) -> list[str]:
    """File-safe scene ids (characters outside [A-Za-z0-9._-] become '_'), unique."""
    ids, seen = [], set()
    for name in names.tolist():
        base = re.sub(r"[^A-Za-z0-9._-]", "_", name).strip(".") or "scene"
        sid, k = base, 1
        while sid in seen:
            sid, k = f"{base}_{k}", k + 1
        seen.add(sid)
        ids.append(sid)
    return ids


def _load_mesh(path: Path) -> tuple[trimesh.Trimesh | None, str]:
    if not path.is_file():
        return None, f"{path} not found"
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds on broken files; any of them means "unreadable"
        return None, f"{path} unreadable ({type(e).__name__}: {e})"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return None, f"{path} has no triangles"
    lo, hi = mesh.bounds
    if not (np.isfinite(mesh.bounds).all() and hi[0] > lo[0] and hi[2] > lo[2]):
        return None, f"{path} has degenerate bounds {mesh.bounds.tolist()}"
    return mesh, ""


# ----------------------------------------------------------------------------------------------- import


def import_trumans(
    root: str | Path,
    out: str | Path,
    source_fps: float = 30.0,
    overwrite: bool = False,
    progress: bool = True,
    *,
    min_seconds: float = 1.0,
    text_end_inclusive: bool = True,
    contact_ray_above: float = 0.25,
    allow_pickle: bool = False,
) -> ImportReport:
    """Converts a TRUMANS release folder ``root`` into a scemos dataset folder ``out`` (20 fps, metres, y up).

    Args:
      root: the TRUMANS folder (layout in the module docstring).
      out: dataset folder to write (atomically; an existing non-empty folder needs ``overwrite``).
      source_fps: frame rate of the released arrays and of the Action frame numbers.
      min_seconds: runs shorter than this after resampling are skipped.
      text_end_inclusive: the ``end`` of an Action line is its last frame (True) or one past it (False).
      contact_ray_above: metres above each foot joint from which the support ray is cast.
      allow_pickle: allow object arrays in seg_name.npy / scene_list.npy (only for trusted files).
    Returns:
      the :class:`ImportReport`. Raises :class:`TrumansError` on a malformed folder and
      ``format.DatasetError`` when nothing usable remains (e.g. no 80-frame train window for the statistics).
    """
    root, out = Path(root), Path(out)
    source_fps = float(source_fps)
    if not (math.isfinite(source_fps) and source_fps > 0):
        raise TrumansError(f"source fps must be a positive number, got {source_fps}")
    if out.exists() and any(out.iterdir()) and not overwrite:  # fail before the long conversion, not after
        raise FileExistsError(f"{out}: exists and is not empty (pass overwrite to replace it)")
    report = ImportReport(root=str(root), out=str(out), source_fps=source_fps)
    folder = _read_folder(root, allow_pickle, report)
    report.objects = _object_summary(root, report.frames_read, report)
    report.fallback_used = folder.joints is None
    report.positions_source = (
        "human_joints.npy[:, :22]"
        if folder.joints is not None
        else "forward kinematics of the rotations with skeleton.REST_OFFSETS (human_joints.npy missing)"
    )
    runs = _find_runs(folder, source_fps, report)

    # Texts, per segment.
    action_dir = next((root / d for d in ACTION_DIRS if (root / d).is_dir()), None)
    report.action_dir = action_dir.name if action_dir else ""
    seg_names = sorted(_segment_names(folder.seg))
    actions: dict[str, list[ActionLine]] = {}
    text_segments: dict[str, set[str]] = defaultdict(set)
    for name in seg_names:
        f = action_dir / f"{name}.txt" if action_dir else None
        if f is None or not f.is_file():
            report.missing_action_files.append(name)
            continue
        lines, bad = parse_action_file(f, text_end_inclusive)
        actions[name] = lines
        report.malformed_text_lines += bad
        report.text_lines += len(lines)
        for a in lines:
            text_segments[a.text].add(name)
    report.texts_shared_across_segments = sum(1 for s in text_segments.values() if len(s) > 1)

    min_frames = max(1, math.ceil(min_seconds * FPS - _EPS))
    by_scene: dict[int, list[_Run]] = defaultdict(list)
    for run in runs:
        if run.length < min_frames:
            report.runs_skipped_short += 1
        else:
            by_scene[run.scene].append(run)

    scene_ids = _scene_ids(folder.scenes)
    info = {
        "source_fps": source_fps,
        "scene_numbering": "1-based position in scene_list.npy; split 1-70 train, 71-80 val, 81-100 test",
        "text_frames": "Action frame numbers are frame_id values, end "
        + ("inclusive" if text_end_inclusive else "exclusive"),
        "positions": report.positions_source,
        "contact_ray_above": contact_ray_above,
        "scenes": {},
        "sequence_sources": {},
    }
    writer = DatasetWriter(out, name="trumans", source="trumans", overwrite=overwrite, info=info)
    attached_lines: set[tuple[str, int]] = set()
    bar = tqdm(total=sum(len(v) for v in by_scene.values()), desc="TRUMANS runs", disable=not progress)
    for scene in sorted(by_scene):
        scene_runs = by_scene[scene]
        number = scene + 1
        name, sid = str(folder.scenes[scene]), scene_ids[scene]
        split = scene_split(number)
        if split is None:
            report.runs_skipped_no_split += len(scene_runs)
            report.warnings.append(f"scene {name!r} is number {number} (> 100): no official split, skipped")
            bar.update(len(scene_runs))
            continue
        mesh_path = root / MESH_DIR / f"{name}.obj"
        mesh, why = _load_mesh(mesh_path)
        if mesh is None:
            report.missing_meshes.append(f"{name} (scene {number}): {why}")
            report.runs_skipped_missing_mesh += len(scene_runs)
            bar.update(len(scene_runs))
            continue
        lo, hi = mesh.bounds
        meta = SceneMeta(
            id=sid, mesh="", floor_min=(float(lo[0]), float(lo[2])), floor_max=(float(hi[0]), float(hi[2])),
            wall_height=float(hi[1] - lo[1]), objects=(),
        )  # fmt: skip
        writer.add_scene(meta, mesh_path, split)
        info["scenes"][sid] = {"name": name, "number": number, "split": split}
        report.scenes_per_split[split] += 1
        for run in scene_runs:
            seq_id = f"{run.seg}_{run.index}"
            pos, rot, con = _convert_run(folder, run, source_fps, mesh, contact_ray_above)
            first = int(folder.frame_id[run.start])
            spans = spans_for_run(actions.get(run.seg, []), first, run.length, source_fps, text_end_inclusive)
            covered = np.zeros(run.length, bool)
            for k0, k1, _, line in spans:
                covered[k0:k1] = True
                attached_lines.add((run.seg, line))
            writer.add_sequence(
                seq_id, scene=sid, split=split, positions=pos, rotations=rot, contacts=con,
                texts=[(k0, k1, text) for k0, k1, text, _ in spans],
            )  # fmt: skip
            info["sequence_sources"][seq_id] = [run.seg, first, int(folder.frame_id[run.stop - 1])]
            report.sequences_per_split[split] += 1
            report.frames_per_split[split] += run.length
            report.texts_attached += len(spans)
            report.frames_without_text += int((~covered).sum())
            bar.update(1)
    bar.close()
    report.text_lines_unattached = report.text_lines - len(attached_lines)
    info["report"] = report.to_json()
    if report.sequences_written == 0:
        raise TrumansError(f"{root}: no sequence could be imported\n{report.to_text()}")
    writer.finish(progress=progress)
    return report


def _convert_run(folder: _Folder, run: _Run, source_fps: float, mesh: trimesh.Trimesh, ray_above: float):
    """One run -> positions [T, J, 3], quaternions [T, J, 4] (float32), contacts [T, 4] (uint8) at 20 fps."""
    sl = slice(run.start, run.stop)
    aa = np.concatenate(
        [
            np.asarray(folder.orient[sl], np.float64)[:, None, :],
            np.asarray(folder.pose[sl], np.float64).reshape(-1, 21, 3),
        ],
        axis=1,
    )  # [n, J, 3]
    rot = resample_rotations(R.axis_angle_to_quat(aa), source_fps)  # [T, J, 4]
    if folder.joints is not None:
        pos = resample_positions(np.asarray(folder.joints[sl, :NUM_JOINTS], np.float64), source_fps)
    else:
        root = resample_positions(np.asarray(folder.transl[sl], np.float64), source_fps) + SMPLX_PELVIS_REST
        pos, _ = forward_kinematics(R.quat_to_matrix(rot), root)
    feet = pos[:, np.asarray(FOOT_JOINTS)]  # [T, 4, 3]
    surface = support_heights(mesh, feet, ray_above)  # [T, 4]
    con = foot_contacts(pos.astype(np.float32), surface_height=surface.astype(np.float32))
    return pos.astype(np.float32), rot.astype(np.float32), con.astype(np.uint8)


def import_trumans_main(root, out, source_fps: float = 30.0, overwrite: bool = False) -> int:
    """CLI body of ``scemos data import-trumans``: imports, prints the report, returns the exit code."""
    try:
        report = import_trumans(root, out, source_fps=source_fps, overwrite=overwrite, progress=True)
    except (TrumansError, DatasetError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(report.to_text())
    return 0
