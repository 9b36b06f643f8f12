"""Scene meshes: validated loading and the bounds checks the scene-cue code relies on.

A scene mesh is a triangle mesh in metres, world y up, floor at y = 0 (PLY or OBJ). Faces keep the order of the
file (``process=False``), so the ``faces`` ranges of the scene metadata (:mod:`scemos_jax.scene.meta`) index
the loaded mesh directly.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import trimesh

from scemos_jax.scene.meta import SceneMeta

MESH_SUFFIXES = (".ply", ".obj")


class SceneMeshError(ValueError):
    """A scene mesh that cannot be used; the message names the file and the problem."""


def load_scene_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Loads a PLY/OBJ scene mesh as one :class:`trimesh.Trimesh` (metres, y up).

    Multi-part files (an OBJ with several objects or materials) are merged into one mesh. Vertices are not
    merged and faces not reordered, so metadata face ranges stay valid for PLY files written by this project.

    Raises :class:`SceneMeshError` naming the file for a missing file, an unsupported or unreadable format, a
    mesh without faces and non-finite vertex coordinates.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneMeshError(f"{path}: scene mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise SceneMeshError(f"{path}: unsupported mesh format {path.suffix!r}; expected one of {MESH_SUFFIXES}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds (ValueError, KeyError, struct.error, ...)
        raise SceneMeshError(f"{path}: unreadable mesh ({type(e).__name__}: {e})") from None
    if isinstance(mesh, list):  # some loaders return the parts of an empty file as a list
        mesh = trimesh.util.concatenate(mesh) if mesh else trimesh.Trimesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise SceneMeshError(f"{path}: does not contain a triangle mesh (got {type(mesh).__name__})")
    if len(mesh.faces) == 0:
        raise SceneMeshError(f"{path}: mesh has no faces")
    check_finite(mesh, str(path))
    return mesh


def check_finite(mesh: trimesh.Trimesh, src: str = "<mesh>") -> None:
    """Raises :class:`SceneMeshError` if any vertex coordinate is NaN or infinite."""
    v = np.asarray(mesh.vertices)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise SceneMeshError(
            f"{src}: {int(bad.sum())} vertices have non-finite coordinates (first: {int(np.argmax(bad))})"
        )


def mesh_bounds(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds ``(min [3], max [3])`` in world metres (float64)."""
    v = np.asarray(mesh.vertices, np.float64)
    return v.min(axis=0), v.max(axis=0)


def check_meta_matches(mesh: trimesh.Trimesh, meta: SceneMeta, src: str = "<mesh>", tol: float = 0.05) -> None:
    """Checks that scene metadata describes this mesh: every object's ``faces`` range lies inside the mesh's
    faces and the object's faces lie inside its ``box_min``/``box_max`` (within ``tol`` metres).

    Raises :class:`SceneMeshError` naming ``src`` and the object.
    """
    n = len(mesh.faces)
    for o in meta.objects:
        a, b = o.faces
        if b > n:
            raise SceneMeshError(f"{src}: object {o.name!r} names faces [{a}, {b}) but the mesh has {n} faces")
        if b == a:
            continue
        pts = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[a:b].ravel()]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if (lo < np.asarray(o.box_min) - tol).any() or (hi > np.asarray(o.box_max) + tol).any():
            raise SceneMeshError(
                f"{src}: faces [{a}, {b}) of object {o.name!r} span {lo.round(3).tolist()}..{hi.round(3).tolist()}, "
                f"outside its box {list(o.box_min)}..{list(o.box_max)}"
            )


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    """sha256 hex digest of the vertex and face arrays: identifies a mesh's geometry for caches."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()
