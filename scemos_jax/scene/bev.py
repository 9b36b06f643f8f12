"""Bird's-eye-view (BEV) RGB renders of a scene with Mitsuba 3, the planner's image cue.

Two views (``view``): ``"corner"`` (the default, the paper's): the camera sits at an elevated corner of the room
and looks at the character; ``"ego"``: the camera looks straight down at the character from ``EGO_HEIGHT``
with the image turned with the body, its forward (heading) pointing to the top of the image and its right to
the image's right, so that "ahead and to my left" is the same place in every image, as it is in the planner's
canonical token frame (:func:`ego_camera`). For the corner view: Of the four
corners of the walkable rectangle (metadata ``floor_min``/``floor_max``, inset from the walls; a user mesh
without metadata uses its x/z bounds), the one that sees most of a standing body at the character's position is
chosen: rays are cast with trimesh from each corner to points on a vertical segment at (x, z), heights
0.2..1.6 m, and the unoccluded ones are counted; ties go to the first corner in the fixed order
(min x, min z), (max x, min z), (max x, max z), (min x, max z).

Colours: each metadata object's faces ``[start, stop)`` get its ``color``; objects labelled floor / wall /
ceiling and all faces not claimed by an object get neutral colours (horizontal faces near y = 0 are floor, the
rest walls). A mesh without metadata is grey, lighter with height (:func:`face_colors`). Lighting is a constant
environment plus a directional "sun" from over the camera's shoulder (slanted to its right), so tops, sides and
shadows of furniture read differently and every corner's view is lit alike. A magenta cylinder (optional, on by
default) marks where the character stands, on the top surface under it.

Renders are deterministic: the same inputs, variant and seed give identical pixels. The Mitsuba variant is
``cuda_ad_rgb`` when a CUDA GPU works, else ``llvm_ad_rgb`` when LLVM works (needs libLLVM >= 19 on Debian
12), else ``scalar_rgb``; candidates are probed in a child process so that a crashing LLVM cannot take the
caller down. ``SCEMOS_MITSUBA_VARIANT`` overrides the choice.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

from scemos_jax import fileio
from scemos_jax.scene.mesh import mesh_bounds
from scemos_jax.scene.meta import SceneMeta
from scemos_jax.scene.raster import raycast_down

log = logging.getLogger(__name__)

BEV_VERSION = 1  # bump when the image for given settings changes (feature caches key on it)
RESOLUTION = 224
FOV = 60.0  # degrees, horizontal (square images: also vertical)
HEIGHT = 2.8  # camera height, metres
INSET = 0.3  # camera distance from the walls along x and z, metres
SPP = 16
VIEWS = ("corner", "ego")
EGO_HEIGHT = 6.0  # metres above the floor: the view covers +-5 m around the body at EGO_FOV
EGO_FOV = 80.0  # degrees
BODY_HEIGHTS = tuple(np.linspace(0.2, 1.6, 8).round(3))  # visibility probes on a standing body, metres

FLOOR_COLOR = (0.62, 0.60, 0.56)
WALL_COLOR = (0.82, 0.82, 0.80)
CEILING_COLOR = (0.90, 0.90, 0.90)
NEUTRAL = {"floor": FLOOR_COLOR, "wall": WALL_COLOR, "ceiling": CEILING_COLOR}
MARKER_COLOR = (1.0, 0.0, 1.0)
MARKER_RADIUS = 0.15  # metres
MARKER_HEIGHT = 0.08  # metres
ENV_RADIANCE = 0.45
SUN_SLANT = (0.2, 0.12)  # sun travel direction = down + 0.2 camera-forward + 0.12 camera-right (normalised);
# steep, so the walls behind the camera cast short shadows
SUN_IRRADIANCE = 2.2

VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")

_PROBE = """
import sys
import mitsuba as mi
mi.set_variant(sys.argv[1])
scene = mi.load_dict({"type": "scene", "s": {"type": "sphere"}, "integrator": {"type": "direct"},
    "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}}})
img = mi.render(scene, spp=1)
assert img.shape == (8, 8, 3)
"""


def _has_cuda_device() -> bool:
    return any(Path(p).exists() for p in ("/dev/nvidiactl", "/dev/nvidia0"))


@functools.cache
def _variant_works(variant: str) -> bool:
    """Renders a tiny scene with ``variant`` in a child process (a broken LLVM segfaults the process)."""
    try:
        r = subprocess.run(
            [sys.executable, "-c", _PROBE, variant], capture_output=True, timeout=120, check=False
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


@functools.cache
def select_variant() -> str:
    """The Mitsuba variant renders use: ``$SCEMOS_MITSUBA_VARIANT``, else the first of cuda_ad_rgb, llvm_ad_rgb
    that works here, else scalar_rgb. Probed once per process."""
    import mitsuba as mi

    forced = os.environ.get("SCEMOS_MITSUBA_VARIANT")
    if forced:
        if forced not in mi.variants():
            raise ValueError(f"SCEMOS_MITSUBA_VARIANT={forced!r} is not a Mitsuba variant here ({mi.variants()})")
        return forced
    available = set(mi.variants())
    for v in VARIANTS[:-1]:
        if v not in available or (v.startswith("cuda") and not _has_cuda_device()):
            continue
        if _variant_works(v):
            return v
        log.info("Mitsuba variant %s does not work here; trying the next", v)
    if "llvm_ad_rgb" in available:
        log.warning("Mitsuba's llvm_ad_rgb does not work (Debian: apt-get install libllvm19); rendering with the "
                    "slower scalar_rgb")  # fmt: skip
    return "scalar_rgb"


def _mitsuba(variant: str | None):
    import mitsuba as mi

    variant = variant or select_variant()
    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


# ------------------------------------------------------------------------------------------------- camera


@dataclasses.dataclass(frozen=True)
class BevCamera:
    """A pinhole camera: world positions in metres, ``fov`` horizontal in degrees, square ``resolution``."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float = FOV
    resolution: int = RESOLUTION

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera axes in the world: forward, right (image +column), down (image +row)."""
        o, t, up = (np.asarray(a, np.float64) for a in (self.origin, self.target, self.up))
        fwd = (t - o) / np.linalg.norm(t - o)
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        return fwd, right, down

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points ``[..., 3]`` -> (pixel coordinates ``[..., 2]`` as (column, row) with pixel centres at
        +0.5, depth along the view axis ``[...]`` in metres; points behind the camera have depth <= 0)."""
        fwd, right, down = self.basis()
        d = np.asarray(points, np.float64) - np.asarray(self.origin, np.float64)
        depth = d @ fwd
        f = 0.5 * self.resolution / np.tan(np.radians(self.fov) / 2)
        safe = np.where(np.abs(depth) > 1e-9, depth, 1e-9)
        col = 0.5 * self.resolution + f * (d @ right) / safe
        row = 0.5 * self.resolution + f * (d @ down) / safe
        return np.stack([col, row], axis=-1), depth


def camera_corners(
    meta: SceneMeta | None, mesh: trimesh.Trimesh | None = None, *, height: float = HEIGHT, inset: float = INSET
) -> np.ndarray:
    """The four candidate camera positions ``[4, 3]`` (metres) in the fixed tie-break order."""
    if meta is not None:
        (x0, z0), (x1, z1) = meta.floor_min, meta.floor_max
    elif mesh is not None:
        lo, hi = mesh_bounds(mesh)
        (x0, z0), (x1, z1) = (lo[0], lo[2]), (hi[0], hi[2])
    else:
        raise ValueError("camera_corners needs scene metadata or a mesh")
    ix = min(inset, 0.25 * (x1 - x0))
    iz = min(inset, 0.25 * (z1 - z0))
    xs, zs = (x0 + ix, x1 - ix), (z0 + iz, z1 - iz)
    return np.array([[xs[0], height, zs[0]], [xs[1], height, zs[0]], [xs[1], height, zs[1]], [xs[0], height, zs[1]]])


def visible_counts(mesh: trimesh.Trimesh, origins: np.ndarray, at_xz, body_heights=BODY_HEIGHTS) -> np.ndarray:
    """For each camera origin ``[C, 3]``: how many body points (x, h, z), h in ``body_heights``, the mesh does
    not occlude -> ``[C]`` int."""
    origins = np.asarray(origins, np.float64)
    pts = np.array([[at_xz[0], h, at_xz[1]] for h in body_heights], np.float64)  # [P, 3]
    o = np.repeat(origins, len(pts), axis=0)  # [C*P, 3]
    p = np.tile(pts, (len(origins), 1))
    d = p - o
    dist = np.linalg.norm(d, axis=-1)
    dirs = d / dist[:, None]
    free = np.ones(len(o), bool)
    loc, ray, _ = mesh.ray.intersects_location(o, dirs, multiple_hits=False)
    if len(ray):
        hit = np.linalg.norm(loc - o[ray], axis=-1)
        # A surface within 2 cm of the probe point (e.g. a seat under it) does not block the view of it.
        free[ray[hit < dist[ray] - 0.02]] = False
    return free.reshape(len(origins), len(pts)).sum(axis=1)


def _look_up(origin: np.ndarray, target: np.ndarray) -> np.ndarray:
    fwd = target - origin
    fwd /= np.linalg.norm(fwd)
    if abs(fwd[1]) < 0.999:
        return np.array([0.0, 1.0, 0.0])
    # Looking straight down: orient the image with world +z (any fixed horizontal axis works).
    return np.array([0.0, 0.0, 1.0])


def choose_camera(
    mesh: trimesh.Trimesh,
    meta: SceneMeta | None,
    at_xz,
    *,
    height: float = HEIGHT,
    inset: float = INSET,
    fov: float = FOV,
    resolution: int = RESOLUTION,
    target_height: float = 0.0,
    body_heights=BODY_HEIGHTS,
) -> BevCamera:
    """The BEV camera for a character at world ``at_xz`` (x, z): the corner with the most unoccluded body
    points (ties: the fixed corner order), looking at ``(x, target_height, z)``."""
    at = np.asarray(at_xz, np.float64).reshape(2)
    corners = camera_corners(meta, mesh, height=height, inset=inset)
    counts = visible_counts(mesh, corners, at, body_heights)
    origin = corners[int(np.argmax(counts))]  # argmax returns the first maximum: the fixed tie order
    target = np.array([at[0], target_height, at[1]])
    if np.linalg.norm(target - origin) < 1e-6:
        raise ValueError(f"camera at {origin.tolist()} coincides with its target")
    up = _look_up(origin, target)
    return BevCamera(tuple(origin.tolist()), tuple(target.tolist()), tuple(up.tolist()), float(fov), int(resolution))


def ego_camera(at_xz, heading: float, *, height: float = EGO_HEIGHT, fov: float = EGO_FOV,
               resolution: int = RESOLUTION) -> BevCamera:  # fmt: skip
    """A camera straight above the character at ``at_xz`` looking down, image up = the body's forward axis
    (heading = yaw about +y of local +Z) and image right = the body's right (local -X)."""
    x, z = (float(v) for v in np.asarray(at_xz, np.float64).reshape(2))
    up = (float(np.sin(heading)), 0.0, float(np.cos(heading)))
    return BevCamera((x, float(height), z), (x, 0.0, z), up, float(fov), int(resolution))


def view_camera(
    mesh, meta, at_xz, heading: float | None = None, *, view: str = "corner", height: float | None = None,
    inset: float = INSET, fov: float | None = None, resolution: int = RESOLUTION, **_,
) -> BevCamera:  # fmt: skip
    """The camera of ``view`` for a character at ``at_xz`` (the ego view needs its ``heading``); other keyword
    arguments (render options) are ignored, so a whole render-options dict can be passed."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if view == "ego":
        if heading is None:
            raise ValueError("the ego view needs the character's heading")
        return ego_camera(at_xz, heading, height=height or EGO_HEIGHT, fov=fov or EGO_FOV, resolution=resolution)
    return choose_camera(mesh, meta, at_xz, height=height or HEIGHT, inset=inset, fov=fov or FOV,
                         resolution=resolution)  # fmt: skip


def camera_yaw(camera: BevCamera) -> float:
    """Yaw (radians about +y) of the camera's horizontal forward axis; for a camera looking straight down, of the
    image's up direction (for an ego camera: the body's heading)."""
    d = np.asarray(camera.target, np.float64) - np.asarray(camera.origin, np.float64)
    if np.hypot(d[0], d[2]) < 1e-6 * np.linalg.norm(d):
        d = np.asarray(camera.up, np.float64)
    return float(np.arctan2(d[0], d[2]))


# ------------------------------------------------------------------------------------------------ colours


def face_colors(mesh: trimesh.Trimesh, meta: SceneMeta | None) -> np.ndarray:
    """Linear RGB reflectance per face ``[F, 3]`` in [0, 1] (see the module docstring for the rules)."""
    faces = np.asarray(mesh.faces)
    tri = np.asarray(mesh.vertices, np.float64)[faces]  # [F, 3, 3]
    centre_y = tri[:, :, 1].mean(axis=1)
    if meta is None:
        top = max(float(centre_y.max()), 1e-6)
        shade = 0.35 + 0.55 * np.clip(centre_y / top, 0.0, 1.0)
        return np.repeat(shade[:, None], 3, axis=1)
    normal_y = np.asarray(mesh.face_normals)[:, 1]
    floor_like = (normal_y > 0.9) & (centre_y < 0.05)  # upward faces at floor level
    colors = np.where(floor_like[:, None], np.asarray(FLOOR_COLOR), np.asarray(WALL_COLOR))
    for o in meta.objects:
        a, b = o.faces
        if b > len(faces):
            raise ValueError(f"scene {meta.id}: object {o.name!r} names faces [{a}, {b}) but the mesh has {len(faces)}")
        colors[a:b] = NEUTRAL.get(o.label, o.color)
    return np.clip(colors, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------- rendering


def _mi_mesh(mi, name: str, vertices: np.ndarray, faces: np.ndarray, color) -> object:
    """A Mitsuba mesh from arrays, with flat (per-face) normals and a two-sided diffuse BSDF."""
    used, inverse = np.unique(faces.ravel(), return_inverse=True)
    v = np.asarray(vertices, np.float32)[used]
    f = inverse.reshape(-1, 3).astype(np.uint32)
    props = mi.Properties()
    # trimesh boxes share corner vertices: per-face normals keep their faces flat instead of smeared.
    props["face_normals"] = True
    rgb = [float(c) for c in color]
    props["bsdf"] = mi.load_dict(
        {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rgb}}}
    )
    m = mi.Mesh(name, len(v), len(f), props=props, has_vertex_normals=False, has_vertex_texcoords=False)
    params = mi.traverse(m)
    # The parameter types differ per variant (JIT arrays vs scalar dynamic arrays): build from their own types.
    params["vertex_positions"] = type(params["vertex_positions"])(v.ravel())
    params["faces"] = type(params["faces"])(f.ravel())
    params.update()
    return m


def _marker_mesh(at_xz, top: float, radius: float, height: float) -> trimesh.Trimesh:
    cyl = trimesh.creation.cylinder(radius=radius, height=height, sections=32)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # axis z -> y
    cyl.apply_translation((float(at_xz[0]), top + 0.5 * height, float(at_xz[1])))
    return cyl


def sun_direction(camera: BevCamera) -> list[float]:
    """Travel direction of the sun: downwards, tilted along the camera's horizontal forward and right axes."""
    fwd, right, _ = camera.basis()
    f = np.array([fwd[0], 0.0, fwd[2]])
    f = f / np.linalg.norm(f) if np.linalg.norm(f) > 1e-6 else np.zeros(3)
    r = np.array([right[0], 0.0, right[2]])
    r = r / np.linalg.norm(r) if np.linalg.norm(r) > 1e-6 else np.zeros(3)
    d = np.array([0.0, -1.0, 0.0]) + SUN_SLANT[0] * f + SUN_SLANT[1] * r
    return (d / np.linalg.norm(d)).tolist()


def linear_to_srgb8(img: np.ndarray) -> np.ndarray:
    """Linear RGB floats -> sRGB-encoded uint8 (IEC 61966-2-1 curve, clipped to [0, 1], rounded)."""
    x = np.clip(np.nan_to_num(np.asarray(img, np.float64)), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def render_bev(
    mesh: trimesh.Trimesh,
    meta: SceneMeta | None,
    at_xz,
    *,
    resolution: int = RESOLUTION,
    fov: float | None = None,
    height: float | None = None,
    spp: int = SPP,
    seed: int = 0,
    marker: bool = True,
    inset: float = INSET,
    camera: BevCamera | None = None,
    marker_radius: float = MARKER_RADIUS,
    marker_color=MARKER_COLOR,
    variant: str | None = None,
    view: str = "corner",
    heading: float | None = None,
) -> np.ndarray:
    """Renders the BEV image of ``mesh`` for a character at world ``at_xz`` (x, z) -> uint8 ``[H, W, 3]`` sRGB.

    resolution  image width = height, pixels
    fov         horizontal field of view, degrees (default FOV, EGO_FOV for the ego view)
    height      camera height above the floor, metres (default HEIGHT / EGO_HEIGHT; ignored with ``camera``)
    spp, seed   samples per pixel and sampler seed (same inputs and seed -> identical pixels)
    marker      draw the character-position marker (a magenta cylinder on the surface under ``at_xz``)
    camera      a :class:`BevCamera` to use instead of :func:`view_camera`'s choice
    variant     Mitsuba variant; default :func:`select_variant`
    view        "corner" or "ego" (module docstring); ``heading`` (radians) is the character's, for "ego"
    """
    if resolution < 8 or spp < 1:
        raise ValueError(f"resolution must be >= 8 and spp >= 1, got {resolution}, {spp}")
    at = np.asarray(at_xz, np.float64).reshape(2)
    if camera is None:
        camera = view_camera(mesh, meta, at, heading, view=view, height=height, inset=inset, fov=fov,
                             resolution=resolution)  # fmt: skip
    mi = _mitsuba(variant)
    colors = face_colors(mesh, meta)
    faces = np.asarray(mesh.faces)
    vertices = np.asarray(mesh.vertices)
    # Faces entirely above the camera (a ceiling) would only block the view from inside the room.
    keep = vertices[faces][:, :, 1].min(axis=1) < camera.origin[1] - 0.01
    shapes = {}
    groups, group_of = np.unique(colors[keep], axis=0, return_inverse=True)
    kept = np.flatnonzero(keep)
    for g, color in enumerate(groups):
        shapes[f"part_{g}"] = _mi_mesh(mi, f"part_{g}", vertices, faces[kept[group_of.ravel() == g]], color)
    if marker:
        # The surface under the character, ignoring anything above the camera (a ceiling).
        top = float(raycast_down(mesh, at[None], start=camera.origin[1] - 0.01)[0])
        m = _marker_mesh(at, top, marker_radius, MARKER_HEIGHT)
        # Plain diffuse: a self-lit marker would be one more light to sample, costing time and adding noise.
        shapes["marker"] = _mi_mesh(mi, "marker", m.vertices, m.faces, marker_color)
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct"},
            "sensor": {
                "type": "perspective",
                "fov": float(camera.fov),
                "fov_axis": "x",
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=list(camera.origin), target=list(camera.target), up=list(camera.up)
                ),
                "film": {
                    "type": "hdrfilm",
                    "width": camera.resolution,
                    "height": camera.resolution,
                    "rfilter": {"type": "box"},
                    "pixel_format": "rgb",
                },
                # Stratified (multi-jittered) samples: far less noise than independent ones at 16 spp.
                "sampler": {"type": "multijitter", "sample_count": int(spp)},
            },
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": ENV_RADIANCE}},
            "sun": {
                "type": "directional",
                "direction": sun_direction(camera),
                "irradiance": {"type": "rgb", "value": SUN_IRRADIANCE},
            },
            **shapes,
        }
    )
    img = mi.render(scene, seed=int(seed), spp=int(spp))
    return linear_to_srgb8(np.asarray(img))


def bev_settings_id(
    *, resolution: int = RESOLUTION, fov: float | None = None, height: float | None = None, spp: int = SPP,
    seed: int = 0, marker: bool = True, inset: float = INSET, variant: str | None = None, view: str = "corner",
) -> str:  # fmt: skip
    """A string naming everything that determines a BEV image besides the scene and position (for caches)."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    variant = variant or select_variant()
    ego = view == "ego"
    fov = fov or (EGO_FOV if ego else FOV)
    height = height or (EGO_HEIGHT if ego else HEIGHT)
    return (
        f"bev-v{BEV_VERSION}-{variant}-r{resolution}-fov{fov:g}-h{height:g}-in{inset:g}-spp{spp}-s{seed}"
        f"-m{int(bool(marker))}" + ("-ego" if ego else "")
    )


def show_bev(dataset_dir, scene_id: str, at_xz, out_png, **opts) -> np.ndarray:
    """Renders scene ``scene_id`` of a dataset for a character at ``at_xz`` and writes a PNG atomically.

    ``opts`` go to :func:`render_bev`. Returns the image (uint8 [H, W, 3]).
    """
    from PIL import Image

    from scemos_jax.data.format import load_dataset
    from scemos_jax.scene.mesh import load_scene_mesh

    ds = load_dataset(dataset_dir, require_stats=False, check_values=False)
    meta = ds.scene_meta(scene_id)
    mesh = load_scene_mesh(ds.scene_mesh_path(scene_id))
    img = render_bev(mesh, meta, at_xz, **opts)
    with fileio.atomic_path(out_png, ".png") as tmp:
        Image.fromarray(img).save(tmp, format="PNG")
    return img
