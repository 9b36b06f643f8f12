"""BVH export of a skeleton animation (readable by Blender, MotionBuilder, bvhacker, ...).

The hierarchy is the 22-joint SMPL-X body tree with the fixed rest offsets of scemos_jax/skeleton.py; every
joint has three rotation channels in ``Zrotation Xrotation Yrotation`` order (degrees; intrinsic, so a joint's
rotation is Rz @ Rx @ Ry), the root also three position channels. Units are metres, y up, as everywhere in
the project. The root channels carry the pelvis trajectory; the other joints' positions follow from the
rotations and the rest offsets (a BVH has one set of bone lengths, so a body of other proportions is shown
with the rest skeleton's).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from scemos_jax.fileio import atomic_path
from scemos_jax.rotations import quat_to_matrix
from scemos_jax.skeleton import JOINT_NAMES, PARENTS, REST_OFFSETS

ORDER = "ZXY"


def _children(j: int) -> list[int]:
    return [c for c in range(len(PARENTS)) if PARENTS[c] == j]


def write_bvh(path: str | Path, rotations: np.ndarray, root_positions: np.ndarray, *, fps: int = 20,
              offsets: np.ndarray = REST_OFFSETS) -> Path:  # fmt: skip
    """Writes a BVH file. rotations: [T, J, 4] quaternions (w, x, y, z) or [T, J, 3, 3] matrices, joint 0
    global, others local; root_positions: [T, 3] world pelvis positions (metres)."""
    rot = np.asarray(rotations, np.float64)
    mats = quat_to_matrix(rot) if rot.shape[-1] == 4 else rot
    t, j = mats.shape[:2]
    if j != len(JOINT_NAMES) or root_positions.shape != (t, 3):
        raise ValueError(f"write_bvh: expected rotations [T, {len(JOINT_NAMES)}, ...] and root [T, 3], got "
                         f"{rot.shape} and {root_positions.shape}")  # fmt: skip
    # scipy's upper-case sequences are intrinsic: "ZXY" gives R = Rz @ Rx @ Ry, the BVH channel order.
    eul = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_euler(ORDER, degrees=True).reshape(t, j, 3)
    lines = ["HIERARCHY"]

    def emit(joint: int, depth: int) -> None:
        pad = "  " * depth
        off = offsets[joint]
        head = "ROOT" if joint == 0 else "JOINT"
        lines.append(f"{pad}{head} {JOINT_NAMES[joint]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        chans = "6 Xposition Yposition Zposition" if joint == 0 else "3"
        lines.append(f"{pad}  CHANNELS {chans} Zrotation Xrotation Yrotation")
        kids = _children(joint)
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET 0.000000 0.050000 0.000000")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    order = _dfs_order()
    lines += ["MOTION", f"Frames: {t}", f"Frame Time: {1.0 / fps:.6f}"]
    for f in range(t):
        vals = [*root_positions[f].tolist()]
        for jj in order:
            vals += eul[f, jj].tolist()
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    path = Path(path)
    with atomic_path(path, ".bvh") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


def _dfs_order() -> list[int]:
    """Joints in the order their channels appear in the file (depth first, children in index order)."""
    out = []

    def visit(j):
        out.append(j)
        for c in _children(j):
            visit(c)

    visit(0)
    return out


def read_bvh(path: str | Path) -> tuple[list[str], list[int], np.ndarray, np.ndarray, float]:
    """(joint names, parents, offsets [J, 3], channel values [T, C], frame time) of a BVH file (any joint
    names; the channel layout must be write_bvh's: 6 for the root, 3 per joint)."""
    tokens = Path(path).read_text().split()
    names, parents, offsets = [], [], []
    stack: list[int] = []  # open blocks: joint index, or -1 for an End Site
    pending, i = None, 0
    while tokens[i] != "MOTION":
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            pending = tokens[i + 1]
            i += 2
            continue
        if tok == "End":
            pending = -1
            i += 2
            continue
        if tok == "{":
            if pending == -1:
                stack.append(-1)
            else:
                parents.append(next((s for s in reversed(stack) if s >= 0), -1))
                names.append(pending)
                offsets.append(None)
                stack.append(len(names) - 1)
            pending = None
        elif tok == "}":
            stack.pop()
        elif tok == "OFFSET":
            if stack and stack[-1] >= 0:
                offsets[stack[-1]] = [float(v) for v in tokens[i + 1 : i + 4]]
            i += 4
            continue
        i += 1
    frames = int(tokens[tokens.index("Frames:", i) + 1])
    k = tokens.index("Time:", i)
    frame_time = float(tokens[k + 1])
    values = np.asarray(tokens[k + 2 :], np.float64).reshape(frames, -1)
    return names, parents, np.asarray(offsets, np.float64), values, frame_time


def bvh_positions(path: str | Path) -> np.ndarray:
    """World joint positions [T, J, 3] of a write_bvh file by forward kinematics of its channels (in the
    file's joint order)."""
    names, parents, offsets, values, _ = read_bvh(path)
    t, j = len(values), len(names)
    root = values[:, :3]
    eul = values[:, 3:].reshape(t, j, 3)
    mats = Rotation.from_euler(ORDER, eul.reshape(-1, 3), degrees=True).as_matrix().reshape(t, j, 3, 3)
    glob_r = [None] * j
    pos = np.zeros((t, j, 3))
    for k in range(j):
        p = parents[k]
        if p < 0:
            glob_r[k], pos[:, k] = mats[:, k], root
        else:
            glob_r[k] = glob_r[p] @ mats[:, k]
            pos[:, k] = pos[:, p] + np.einsum("tij,j->ti", glob_r[p], offsets[k])
    return pos
