"""Pictures of scenes and motions without a GPU: a top view (PNG) and an animated perspective view (GIF).

Both draw the scene mesh with the painter's algorithm (triangles sorted back to front, Lambert shading) in
Pillow, coloured from the scene metadata's object face ranges, and the 22-joint skeleton as lines on top.
World units metres, y up. These are for inspection; the bird's-eye view the planner sees is the Mitsuba
render in ``scemos_jax.scene.bev``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw

from scemos_jax.scene.meta import SceneMeta
from scemos_jax.skeleton import PARENTS

_DEFAULT_COLORS = {"floor": (0.82, 0.80, 0.76), "wall": (0.70, 0.72, 0.75)}
_GREY = (0.65, 0.65, 0.65)
_LIGHT = np.array([-0.4, 0.8, -0.45]) / np.linalg.norm([-0.4, 0.8, -0.45])  # from the camera's side


def face_colors(mesh: trimesh.Trimesh, meta: SceneMeta | None) -> np.ndarray:
    """RGB in [0, 1] per face [F, 3]: the object's colour for faces in its range, else a neutral grey."""
    colors = np.tile(np.asarray(_GREY, np.float64), (len(mesh.faces), 1))
    if meta is not None:
        for o in meta.objects:
            a, b = o.faces
            colors[a:b] = _DEFAULT_COLORS.get(o.label, o.color) if o.label in _DEFAULT_COLORS else o.color
    return colors


class Camera:
    """A pinhole (or orthographic top-down) camera mapping world points [..., 3] to pixels [..., 2] + depth."""

    def __init__(self, eye, target, size: int, fov_deg: float = 55.0, ortho_extent: float | None = None):
        self.eye = np.asarray(eye, np.float64)
        self.size = size
        self.ortho = ortho_extent
        fwd = np.asarray(target, np.float64) - self.eye
        fwd /= np.linalg.norm(fwd)
        up = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.99 else np.array([0.0, 0.0, -1.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        self.rot = np.stack([right, np.cross(right, fwd), fwd])  # rows: x right, y up, z forward
        self.f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = (np.asarray(p, np.float64) - self.eye) @ self.rot.T
        if self.ortho is not None:
            s = self.size / (2 * self.ortho)
            uv = np.stack([c[..., 0] * s, -c[..., 1] * s], -1) + self.size / 2
        else:
            z = np.maximum(c[..., 2], 1e-3)
            uv = np.stack([c[..., 0] / z * self.f, -c[..., 1] / z * self.f], -1) + self.size / 2
        return uv, c[..., 2]

    @classmethod
    def top(cls, meta_or_bounds, size: int) -> Camera:
        lo, hi = _floor_rect(meta_or_bounds)
        centre = np.array([(lo[0] + hi[0]) / 2, 0.0, (lo[1] + hi[1]) / 2])
        extent = 0.5 * max(hi[0] - lo[0], hi[1] - lo[1]) + 0.3
        return cls(centre + [0, 20.0, 0], centre, size, ortho_extent=extent)

    @classmethod
    def corner(cls, meta_or_bounds, size: int, fov_deg: float = 60.0) -> Camera:
        """Looking down at the room centre from above its (-x, -z) corner, far enough to see the whole floor."""
        lo, hi = _floor_rect(meta_or_bounds)
        centre = np.array([(lo[0] + hi[0]) / 2, 0.0, (lo[1] + hi[1]) / 2])
        diag = float(np.hypot(hi[0] - lo[0], hi[1] - lo[1]))
        out = np.array([lo[0], 0.0, lo[1]]) - centre
        out /= np.linalg.norm(out)
        eye = centre + out * 0.75 * diag + np.array([0.0, 0.85 * diag, 0.0])
        return cls(eye, centre, size, fov_deg=fov_deg)


def _floor_rect(meta_or_bounds):
    if isinstance(meta_or_bounds, SceneMeta):
        return np.asarray(meta_or_bounds.floor_min), np.asarray(meta_or_bounds.floor_max)
    lo, hi = meta_or_bounds
    return np.asarray(lo)[[0, 2]], np.asarray(hi)[[0, 2]]


def draw_scene(mesh: trimesh.Trimesh, meta: SceneMeta | None, cam: Camera, skip_ceiling_walls: bool = True):
    """Background image of the scene. Walls between the camera and the room are left out so it stays visible."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # [F, 3, 3]
    normals = np.asarray(mesh.face_normals)
    colors = face_colors(mesh, meta)
    keep = np.ones(len(tri), bool)
    if skip_ceiling_walls and meta is not None:
        centre = np.array([(meta.floor_min[0] + meta.floor_max[0]) / 2, (meta.floor_min[1] + meta.floor_max[1]) / 2])
        for o in meta.objects:
            mid = 0.5 * (np.asarray(o.box_min) + np.asarray(o.box_max))[[0, 2]]
            # a wall on the camera's side of the room would hide the room
            if o.label == "wall" and np.dot(cam.eye[[0, 2]] - mid, mid - centre) > 0:
                keep[o.faces[0] : o.faces[1]] = False
    uv, depth = cam.project(tri)
    facing = np.einsum("fi,fi->f", normals, cam.eye - tri.mean(1)) > 0  # back-face culling
    keep &= facing & (depth > 0.05).all(1)
    order = np.argsort(-depth.mean(1)[keep] if cam.ortho is None else tri[keep][:, :, 1].max(1))
    shade = 0.6 + 0.4 * np.clip(normals @ _LIGHT, 0, 1)
    img = Image.new("RGB", (cam.size, cam.size), (250, 250, 250))
    d = ImageDraw.Draw(img)
    idx = np.flatnonzero(keep)[order]
    rgb = np.clip(colors * shade[:, None] * 255, 0, 255).astype(np.uint8)
    for f in idx:
        d.polygon([tuple(p) for p in uv[f]], fill=tuple(int(c) for c in rgb[f]))
    return img


def draw_skeleton(img: Image.Image, cam: Camera, joints: np.ndarray, color=(20, 20, 20), width: int = 3):
    uv, _ = cam.project(joints)
    d = ImageDraw.Draw(img)
    for j in range(1, len(PARENTS)):
        d.line([tuple(uv[PARENTS[j]]), tuple(uv[j])], fill=color, width=width)
    r = max(2, width)
    head = uv[15]
    d.ellipse([head[0] - r * 2, head[1] - r * 2, head[0] + r * 2, head[1] + r * 2], outline=color, width=width)


def top_view(mesh, meta, positions: np.ndarray, *, size: int = 640, poses: int = 6) -> Image.Image:
    """Top view of the scene with the pelvis path (blue to red over time) and a few skeleton poses."""
    cam = Camera.top(meta if meta is not None else mesh.bounds, size)
    img = draw_scene(mesh, meta, cam)
    uv, _ = cam.project(positions[:, 0] + [0, 3.0, 0])
    d = ImageDraw.Draw(img)
    n = len(uv)
    for t in range(n - 1):
        a = t / max(n - 1, 1)
        d.line([tuple(uv[t]), tuple(uv[t + 1])], fill=(int(255 * a), 40, int(255 * (1 - a))), width=3)
    for t in np.linspace(0, n - 1, poses).astype(int):
        a = t / max(n - 1, 1)
        draw_skeleton(img, cam, positions[t] + [0, 3.0, 0], color=(int(200 * a), 30, int(200 * (1 - a))), width=2)
    return img


def animation_bounds(mesh, positions: np.ndarray, reach: float = 4.0) -> np.ndarray:
    """[2, 3] world bounds a user mesh's animation frames (no metadata to give its floor): the mesh within
    ``reach`` metres of the motion, and the motion itself, so the furniture around the body is in view even on a
    large mesh."""
    lo, hi = positions.reshape(-1, 3).min(0), positions.reshape(-1, 3).max(0)
    b = np.asarray(mesh.bounds, np.float64)
    near = np.clip(b, lo - reach, hi + reach)
    return np.stack([np.minimum(near[0], lo), np.maximum(near[1], hi)])


def animate(mesh, meta, positions: np.ndarray, out: str | Path, *, fps: int = 20, every: int = 2, size: int = 420,
            caption: str | None = None) -> Path:  # fmt: skip
    """Animated GIF of the skeleton in the scene from an elevated corner; one frame of every ``every``."""
    out = Path(out)
    cam = Camera.corner(meta if meta is not None else animation_bounds(mesh, positions), size)
    bg = draw_scene(mesh, meta, cam)
    if caption:
        ImageDraw.Draw(bg).text((8, 8), caption, fill=(0, 0, 0))
    frames = []
    for t in range(0, len(positions), every):
        im = bg.copy()
        draw_skeleton(im, cam, positions[t], color=(200, 30, 30), width=3)
        frames.append(im.quantize(colors=128, method=Image.Quantize.MEDIANCUT))
    from scemos_jax.fileio import atomic_path

    with atomic_path(out, ".gif") as tmp:
        frames[0].save(
            tmp, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 * every / fps), loop=0
        )
    return out
