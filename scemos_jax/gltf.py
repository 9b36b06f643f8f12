"""glTF 2.0 binary (GLB) export of a skeleton animation, with the scene mesh (Blender, three.js viewers, ...).

Conventions are the project's and glTF's alike: metres, y up, right-handed, so no axis change is made. Input
quaternions are (w, x, y, z); the file stores glTF's (x, y, z, w), normalised and sign-continuous across frames
(each frame's quaternion is flipped to the hemisphere of the previous one, so LINEAR interpolation takes the
short way).

What the file holds:

- nodes 0 .. J-1: one node per joint of the 22-joint SMPL-X tree of scemos_jax/skeleton.py (node index = joint
  index, node name = joint name, children by ``PARENTS``). A joint node's translation is its rest offset (the
  root's: the first frame's pelvis position) and its rotation the identity: the default node transforms are
  the rest (bind) pose;
- a skin over those nodes, with inverse bind matrices that invert the rest pose's joint world matrices (Blender
  imports it as an armature);
- a skinned body mesh on a root node: a box per bone, from each joint to its parent, rigidly bound to the parent
  joint (JOINTS_0 / WEIGHTS_0 with one weight of 1), plus a box at each end joint (head, hands, feet) bound to
  that joint;
- one animation: a rotation channel per joint (the root's is global, the others local to the parent, as in
  write_bvh) and a translation channel for the root (the world pelvis positions), LINEAR samplers with
  keyframe times t / fps seconds, all float32;
- optionally the scene mesh as a static node: POSITION, NORMAL and, when the trimesh has vertex or face colours,
  COLOR_0 (sRGB colours converted to glTF's linear RGB, alpha dropped; face colours are expanded onto unshared
  vertices with flat normals), otherwise a plain grey material.

The binary layout is GLB 2: a 12-byte header, a JSON chunk padded with spaces and a BIN chunk padded with zeros,
every bufferView 4-byte aligned, min/max on every POSITION accessor and on the animation's time accessor.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import trimesh

from scemos_jax.fileio import atomic_path
from scemos_jax.rotations import matrix_to_quat
from scemos_jax.skeleton import JOINT_NAMES, PARENTS, REST_OFFSETS, rest_positions

GENERATOR = "scemos_jax.gltf"

# glTF componentType codes by NumPy dtype.
_COMPONENT = {
    np.dtype(np.float32): 5126,
    np.dtype(np.uint8): 5121,
    np.dtype(np.uint16): 5123,
    np.dtype(np.uint32): 5125,
}
_SIZE = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4

# Bone boxes: cross-section side (metres); end joints get a box from the joint to a point offset in the rest
# frame (the body faces +Z, its left is +X), with their own side.
_BONE_SIDE = 0.05
_END_BOXES = {
    "head": ((0.0, 0.18, 0.02), 0.14),
    "left_wrist": ((0.10, 0.0, 0.0), 0.06),
    "right_wrist": ((-0.10, 0.0, 0.0), 0.06),
    "left_foot": ((0.0, -0.01, 0.06), 0.07),
    "right_foot": ((0.0, -0.01, 0.06), 0.07),
}
_BODY_COLOR = (0.35, 0.55, 0.85, 1.0)
_SCENE_COLOR = (0.7, 0.7, 0.7, 1.0)


def write_glb(path: str | Path, rotations: np.ndarray, root_positions: np.ndarray, *, fps: float = 20,
              scene_mesh: trimesh.Trimesh | None = None, offsets: np.ndarray = REST_OFFSETS,
              name: str = "scemos") -> Path:  # fmt: skip
    """Writes a GLB file (atomically) and returns its path.

    rotations: [T, J, 4] quaternions (w, x, y, z) or [T, J, 3, 3] matrices, joint 0 global, the others local
    to their parent; root_positions: [T, 3] world pelvis positions (metres, y up); offsets: [J, 3] rest
    offsets (metres); scene_mesh: the room as one trimesh (metres, y up), or None; name: names the scene, skin,
    animation and meshes. Raises ValueError for bad shapes or values, TypeError for a scene_mesh of another type.
    """
    quats, root, offsets = _check_inputs(rotations, root_positions, fps, offsets)
    if scene_mesh is not None and not isinstance(scene_mesh, trimesh.Trimesh):
        raise TypeError(f"write_glb: scene_mesh must be a trimesh.Trimesh or None, got {type(scene_mesh).__name__}")
    buf = _Buffer()
    j = len(JOINT_NAMES)
    nodes: list[dict] = []
    for k in range(j):
        node: dict = {"name": JOINT_NAMES[k], "translation": (root[0] if k == 0 else offsets[k]).tolist()}
        kids = [c for c in range(j) if PARENTS[c] == k]
        if kids:
            node["children"] = kids
        nodes.append(node)

    bind = root[0] + rest_positions(offsets)  # [J, 3] joint world positions in the bind pose
    ibm = np.tile(np.eye(4, dtype=np.float32), (j, 1, 1))
    ibm[:, :3, 3] = -bind
    ibm_acc = buf.add(ibm.transpose(0, 2, 1).reshape(j, 16), "MAT4")  # glTF matrices are column-major
    skin = {"name": name, "joints": list(range(j)), "skeleton": 0, "inverseBindMatrices": ibm_acc}
    pos, nrm, jnt, idx = _body_geometry(bind, offsets)
    body = {
        "attributes": {
            "POSITION": buf.add(pos, "VEC3", target=_ARRAY_BUFFER, bounds=True),
            "NORMAL": buf.add(nrm, "VEC3", target=_ARRAY_BUFFER),
            "JOINTS_0": buf.add(jnt, "VEC4", target=_ARRAY_BUFFER),
            "WEIGHTS_0": buf.add(np.tile(np.float32([1, 0, 0, 0]), (len(pos), 1)), "VEC4", target=_ARRAY_BUFFER),
        },
        "indices": buf.add(idx, "SCALAR", target=_ELEMENT_ARRAY_BUFFER),
        "material": 0,
        "mode": _TRIANGLES,
    }
    materials = [_material(f"{name}_body", _BODY_COLOR)]
    meshes = [{"name": f"{name}_body", "primitives": [body]}]
    nodes.append({"name": f"{name}_body", "mesh": 0, "skin": 0})
    roots = [0, j]

    if scene_mesh is not None:
        prim, material = _scene_primitive(buf, scene_mesh, f"{name}_scene")
        prim["material"] = len(materials)
        materials.append(material)
        meshes.append({"name": f"{name}_scene", "primitives": [prim]})
        nodes.append({"name": f"{name}_scene", "mesh": 1})
        roots.append(len(nodes) - 1)

    times = buf.add((np.arange(len(root)) / fps).astype(np.float32), "SCALAR", bounds=True)
    samplers = [{"input": times, "output": buf.add(quats[:, k], "VEC4"), "interpolation": "LINEAR"} for k in range(j)]
    samplers.append({"input": times, "output": buf.add(root, "VEC3"), "interpolation": "LINEAR"})
    channels = [{"sampler": k, "target": {"node": k, "path": "rotation"}} for k in range(j)]
    channels.append({"sampler": j, "target": {"node": 0, "path": "translation"}})

    doc = {
        "asset": {"version": "2.0", "generator": GENERATOR},
        "scene": 0,
        "scenes": [{"name": name, "nodes": roots}],
        "nodes": nodes,
        "skins": [skin],
        "meshes": meshes,
        "materials": materials,
        "animations": [{"name": name, "samplers": samplers, "channels": channels}],
        "buffers": [{"byteLength": buf.length}],
        "bufferViews": buf.views,
        "accessors": buf.accessors,
    }
    data = _glb(json.dumps(doc, separators=(",", ":")).encode(), buf.data())
    path = Path(path)
    with atomic_path(path, ".glb") as tmp:
        tmp.write_bytes(data)
    return path


def _check_inputs(rotations, root_positions, fps, offsets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated float32 (unit, sign-continuous quaternions (x, y, z, w) [T, J, 4], root [T, 3], offsets [J, 3])."""
    rot = np.asarray(rotations, np.float64)
    root = np.asarray(root_positions, np.float64)
    j = len(JOINT_NAMES)
    is_quat = rot.ndim == 3 and rot.shape[1:] == (j, 4)
    is_mat = rot.ndim == 4 and rot.shape[1:] == (j, 3, 3)
    if not (is_quat or is_mat) or len(rot) == 0 or root.shape != (len(rot), 3):
        raise ValueError(
            f"write_glb: expected rotations [T, {j}, 4] (quaternions w, x, y, z) or [T, {j}, 3, 3] (matrices) "
            f"with T >= 1 and root_positions [T, 3], got {rot.shape} and {root.shape}"
        )
    offsets = np.asarray(offsets, np.float64)
    if offsets.shape != (j, 3):
        raise ValueError(f"write_glb: expected offsets [{j}, 3], got {offsets.shape}")
    if not (np.isfinite(rot).all() and np.isfinite(root).all() and np.isfinite(offsets).all()):
        raise ValueError("write_glb: rotations, root_positions and offsets must be finite")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"write_glb: fps must be a positive number, got {fps!r}")
    q = matrix_to_quat(rot) if is_mat else rot
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if (norm < 1e-6).any():
        raise ValueError("write_glb: rotations contain a zero quaternion")
    q = q / norm
    # Flip each frame's quaternion onto the previous (already flipped) one's hemisphere.
    flip = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)  # [T-1, J]
    q = q * np.concatenate([np.ones((1, j)), np.cumprod(flip, axis=0)])[..., None]
    return q[..., [1, 2, 3, 0]].astype(np.float32), root.astype(np.float32), offsets.astype(np.float32)


class _Buffer:
    """The BIN chunk being built, with its bufferViews and accessors (one 4-byte aligned view per accessor)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, *, target: int | None = None, bounds: bool = False) -> int:
        """Appends array ([count, ...] elements of glTF type ``kind``) and returns its accessor index."""
        a = np.ascontiguousarray(array)
        flat = a.reshape(len(a), _SIZE[kind])
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        raw += bytes(-len(raw) % 4)
        self.parts.append(raw)
        self.length += len(raw)
        self.views.append(view)
        acc = {"bufferView": len(self.views) - 1, "componentType": _COMPONENT[a.dtype], "count": len(a), "type": kind}
        if bounds:
            acc["min"], acc["max"] = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        return b"".join(self.parts)


def _material(name: str, color, double_sided: bool = False) -> dict:
    pbr = {"baseColorFactor": list(color), "metallicFactor": 0.0, "roughnessFactor": 0.8}
    return {"name": name, "pbrMetallicRoughness": pbr, "doubleSided": double_sided}


def _body_geometry(bind: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, ...]:
    """Boxes of the body in the bind pose: positions [V, 3], normals [V, 3] (float32), joints [V, 4] (uint8),
    triangle indices [3F] (uint16)."""
    segments = [(bind[PARENTS[k]], bind[k], _BONE_SIDE, PARENTS[k]) for k in range(1, len(JOINT_NAMES))]
    for joint, (end, side) in _END_BOXES.items():
        k = JOINT_NAMES.index(joint)
        segments.append((bind[k], bind[k] + np.asarray(end, np.float32), side, k))
    pos, nrm, jnt, tri = [], [], [], []
    count = 0
    for a, b, side, k in segments:
        if np.linalg.norm(b - a) < 1e-6:  # a zero offset: no bone to show
            continue
        p, n, t = _box(a, b, side)
        tri.append(t + count)
        count += len(p)
        pos.append(p)
        nrm.append(n)
        jnt.append(np.tile(np.uint8([k, 0, 0, 0]), (len(p), 1)))
    return (np.concatenate(pos).astype(np.float32), np.concatenate(nrm).astype(np.float32), np.concatenate(jnt),
            np.concatenate(tri).reshape(-1).astype(np.uint16))  # fmt: skip


def _box(a: np.ndarray, b: np.ndarray, side: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box from a to b with a square cross-section of the given side: 24 positions, 24 flat normals and 12
    counter-clockwise (outward-facing) triangles."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    length = np.linalg.norm(b - a)
    u = (b - a) / length
    ref = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    v = np.cross(u, ref)
    v /= np.linalg.norm(v)
    half = [u * length / 2, v * side / 2, np.cross(u, v) * side / 2]  # a right-handed frame
    centre = (a + b) / 2
    pos, nrm = [], []
    for k in range(3):
        for sign in (1.0, -1.0):
            n, s, t = sign * half[k], half[(k + 1) % 3], half[(k + 2) % 3]
            if sign < 0:
                s, t = t, s  # keeps s x t along the outward normal n
            c = centre + n
            pos += [c - s - t, c + s - t, c + s + t, c - s + t]
            nrm += [n / np.linalg.norm(n)] * 4
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    tri = (quad[None] + 4 * np.arange(6)[:, None, None]).reshape(-1, 3)
    return np.asarray(pos), np.asarray(nrm), tri


def _scene_primitive(buf: _Buffer, mesh: trimesh.Trimesh, name: str) -> tuple[dict, dict]:
    """The scene mesh's primitive (without its material index) and its material."""
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    if len(f) == 0 or f.shape[1:] != (3,):
        raise ValueError(f"write_glb: scene_mesh must have triangle faces [F, 3] with F >= 1, got {f.shape}")
    if not np.isfinite(v).all():
        raise ValueError("write_glb: scene_mesh vertices must be finite")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"write_glb: scene_mesh faces index vertices outside [0, {len(v)})")
    kind = mesh.visual.kind if isinstance(mesh.visual, trimesh.visual.ColorVisuals) else None
    if kind == "face":  # one colour per face: unshared vertices, flat normals
        pos, nrm = v[f].reshape(-1, 3), np.repeat(mesh.face_normals, 3, axis=0)
        rgb, idx = np.repeat(mesh.visual.face_colors[:, :3], 3, axis=0), np.arange(3 * len(f))
    else:
        pos, nrm, idx = v, mesh.vertex_normals, f.reshape(-1)
        rgb = mesh.visual.vertex_colors[:, :3] if kind == "vertex" else None
    attributes = {
        "POSITION": buf.add(pos.astype(np.float32), "VEC3", target=_ARRAY_BUFFER, bounds=True),
        "NORMAL": buf.add(_unit(nrm), "VEC3", target=_ARRAY_BUFFER),
    }
    if rgb is not None:
        attributes["COLOR_0"] = buf.add(_srgb_to_linear(rgb), "VEC3", target=_ARRAY_BUFFER)
    index_type = np.uint16 if len(pos) < 0xFFFF else np.uint32  # the type's largest value is reserved
    indices = buf.add(idx.astype(index_type), "SCALAR", target=_ELEMENT_ARRAY_BUFFER)
    prim = {"attributes": attributes, "indices": indices, "mode": _TRIANGLES}
    color = (1.0, 1.0, 1.0, 1.0) if rgb is not None else _SCENE_COLOR  # COLOR_0 multiplies the base colour
    return prim, _material(name, color, double_sided=True)


def _unit(n: np.ndarray) -> np.ndarray:
    """Unit float32 normals; zero ones (unreferenced vertices, degenerate faces) become +y."""
    n = np.asarray(n, np.float64)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(length > 1e-12, n / np.maximum(length, 1e-12), [0.0, 1.0, 0.0]).astype(np.float32)


def _srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """uint8 sRGB colours [N, 3] -> float32 linear RGB (glTF's COLOR_0 space)."""
    c = np.asarray(rgb, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _glb(json_chunk: bytes, bin_chunk: bytes) -> bytes:
    """A GLB 2 file: header, JSON chunk padded with spaces, BIN chunk padded with zeros."""
    json_chunk += b" " * (-len(json_chunk) % 4)
    bin_chunk += bytes(-len(bin_chunk) % 4)
    total = 12 + 8 + len(json_chunk) + 8 + len(bin_chunk)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(json_chunk), b"JSON"),
                     json_chunk, struct.pack("<I4s", len(bin_chunk), b"BIN\0"), bin_chunk])  # fmt: skip
