"""glTF (GLB) export, read back with pygltflib and trimesh (not the writer): container layout, joint hierarchy,
animation (forward kinematics of the file reproduces the motion), skin, body mesh, scene mesh, input checks and
atomic writes."""

import json
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from scemos_jax import gltf
from scemos_jax.rotations import axis_angle_to_quat, quat_to_matrix
from scemos_jax.skeleton import JOINT_NAMES, PARENTS, REST_OFFSETS, forward_kinematics

J = len(JOINT_NAMES)
_DTYPES = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _motion(num_frames: int = 30, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random local quaternions (w, x, y, z) [T, J, 4] with random signs, and a wandering root [T, 3]."""
    rng = np.random.default_rng(seed)
    q = axis_angle_to_quat(rng.normal(scale=0.7, size=(num_frames, J, 3)))
    q *= rng.choice([-1.0, 1.0], size=(num_frames, J, 1))
    root = np.cumsum(rng.normal(scale=0.05, size=(num_frames, 3)), axis=0) + [1.0, 0.9, -2.0]
    return q, root


def _room(colors: str | None = None) -> trimesh.Trimesh:
    floor = trimesh.creation.box(extents=(4.0, 0.02, 5.0))
    floor.apply_translation((0.0, -0.01, 0.0))
    table = trimesh.creation.box(extents=(0.8, 0.75, 0.8))
    table.apply_translation((1.0, 0.375, -1.2))
    mesh = trimesh.util.concatenate([floor, table])
    rng = np.random.default_rng(1)
    if colors == "vertex":
        mesh.visual.vertex_colors = rng.integers(0, 256, (len(mesh.vertices), 4), dtype=np.uint8)
    elif colors == "face":
        mesh.visual.face_colors = rng.integers(0, 256, (len(mesh.faces), 4), dtype=np.uint8)
    return mesh


def _load(path: Path) -> tuple[pygltflib.GLTF2, bytes]:
    doc = pygltflib.GLTF2().load(str(path))
    return doc, doc.binary_blob()


def _accessor(doc: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
    """Accessor ``index`` as a [count, components] array decoded from the BIN chunk."""
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    dtype, n = np.dtype(_DTYPES[acc.componentType]).newbyteorder("<"), _SIZES[acc.type]
    assert view.byteStride in (None, dtype.itemsize * n)  # tightly packed
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    assert start + acc.count * n * dtype.itemsize <= (view.byteOffset or 0) + view.byteLength
    return np.frombuffer(blob, dtype, acc.count * n, start).reshape(acc.count, n)


def _channels(doc: pygltflib.GLTF2, blob: bytes) -> dict[tuple[int, str], tuple[np.ndarray, np.ndarray]]:
    """(node, path) -> (keyframe times [K], values [K, C]) of the file's only animation."""
    (anim,) = doc.animations
    out = {}
    for ch in anim.channels:
        sampler = anim.samplers[ch.sampler]
        assert sampler.interpolation == "LINEAR"
        out[ch.target.node, ch.target.path] = (
            _accessor(doc, blob, sampler.input)[:, 0],
            _accessor(doc, blob, sampler.output),
        )
    return out


def _matrix(rotation_xyzw, translation) -> np.ndarray:
    """4x4 matrices [..., 4, 4] from glTF quaternions (x, y, z, w) [..., 4] and translations [..., 3]."""
    rotation_xyzw, translation = np.asarray(rotation_xyzw, np.float64), np.asarray(translation, np.float64)
    m = np.zeros(translation.shape[:-1] + (4, 4))
    m[..., :3, :3] = Rotation.from_quat(rotation_xyzw.reshape(-1, 4)).as_matrix().reshape(m.shape[:-2] + (3, 3))
    m[..., :3, 3], m[..., 3, 3] = translation, 1.0
    return m


def _world_matrices(doc: pygltflib.GLTF2, channels=None) -> dict[int, np.ndarray]:
    """World matrices of every node reachable from the scene ([T, 4, 4] with the animation's keyframes applied,
    else [4, 4] from the nodes' own transforms), by walking the node tree from the scene's roots."""
    world: dict[int, np.ndarray] = {}

    def visit(k: int, parent: np.ndarray) -> None:
        node = doc.nodes[k]
        assert node.matrix is None and node.scale is None
        rot = node.rotation or [0.0, 0.0, 0.0, 1.0]
        trans = node.translation or [0.0, 0.0, 0.0]
        if channels is not None:
            rot = channels[k, "rotation"][1] if (k, "rotation") in channels else np.asarray([rot])
            trans = channels[k, "translation"][1] if (k, "translation") in channels else np.asarray([trans])
            n = max(len(rot), len(trans))
            rot, trans = np.broadcast_to(rot, (n, 4)), np.broadcast_to(trans, (n, 3))
        world[k] = parent @ _matrix(rot, trans)
        for c in node.children or []:
            visit(c, world[k])

    for root in doc.scenes[doc.scene].nodes:
        visit(root, np.eye(4))
    return world


def _joint_parents(doc: pygltflib.GLTF2) -> list[int]:
    parent = [-1] * len(doc.nodes)
    for k, node in enumerate(doc.nodes):
        for c in node.children or []:
            parent[c] = k
    return parent


def test_glb_container_is_valid(tmp_path):
    q, root = _motion(7)
    path = gltf.write_glb(tmp_path / "m.glb", q, root, scene_mesh=_room("vertex"))
    raw = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", raw, 0)
    assert (magic, version, length) == (b"glTF", 2, len(raw))
    json_len, json_type = struct.unpack_from("<I4s", raw, 12)
    assert json_type == b"JSON" and json_len % 4 == 0
    text = raw[20 : 20 + json_len].decode("utf-8")
    assert json.loads(text.rstrip(" "))["asset"]["version"] == "2.0"  # padded with spaces only
    assert len(text) - len(text.rstrip(" ")) < 4
    bin_len, bin_type = struct.unpack_from("<I4s", raw, 20 + json_len)
    assert bin_type == b"BIN\0" and bin_len % 4 == 0 and 28 + json_len + bin_len == len(raw)

    doc, blob = _load(path)
    assert doc.asset.version == "2.0" and "scemos_jax" in doc.asset.generator
    assert len(doc.buffers) == 1 and doc.buffers[0].uri is None and 0 <= bin_len - doc.buffers[0].byteLength <= 3
    assert not any(blob[doc.buffers[0].byteLength :])  # any padding is zeros
    for view in doc.bufferViews:
        assert view.buffer == 0 and view.byteOffset % 4 == 0 and view.byteOffset + view.byteLength <= len(blob)
    for k in range(len(doc.accessors)):
        _accessor(doc, blob, k)  # every accessor lies inside its bufferView
    positions = [p.attributes.POSITION for m in doc.meshes for p in m.primitives]
    times = {s.input for a in doc.animations for s in a.samplers}
    assert len(positions) == 2 and len(times) == 1
    for k in positions + sorted(times):
        data = _accessor(doc, blob, k)
        np.testing.assert_array_equal(doc.accessors[k].min, data.min(axis=0))
        np.testing.assert_array_equal(doc.accessors[k].max, data.max(axis=0))


def test_nodes_follow_the_skeleton(tmp_path):
    q, root = _motion(5)
    doc, _ = _load(gltf.write_glb(tmp_path / "m.glb", q, root))
    assert [n.name for n in doc.nodes[:J]] == list(JOINT_NAMES)
    assert _joint_parents(doc)[:J] == list(PARENTS)
    (skin,) = doc.skins
    assert skin.joints == list(range(J))
    np.testing.assert_allclose(doc.nodes[0].translation, root[0], atol=1e-6)
    np.testing.assert_allclose([n.translation for n in doc.nodes[1:J]], REST_OFFSETS[1:], atol=1e-7)
    skinned = [k for k, n in enumerate(doc.nodes) if n.skin is not None]
    assert len(skinned) == 1 and skinned[0] in doc.scenes[doc.scene].nodes  # a root node, as the spec advises


@pytest.mark.parametrize(("form", "num_frames", "fps"), [("quat", 30, 20), ("matrix", 30, 30), ("quat", 1, 20)])
def test_animation_reproduces_forward_kinematics(tmp_path, form, num_frames, fps):
    q, root = _motion(num_frames, seed=num_frames)
    rotations = quat_to_matrix(q) if form == "matrix" else q
    doc, blob = _load(gltf.write_glb(tmp_path / "m.glb", rotations, root, fps=fps))
    channels = _channels(doc, blob)
    assert set(channels) == {(k, "rotation") for k in range(J)} | {(0, "translation")}
    for times, values in channels.values():
        np.testing.assert_allclose(times, np.arange(num_frames) / fps, rtol=1e-6)
        assert len(values) == num_frames and values.dtype == np.float32
    quats = np.stack([channels[k, "rotation"][1] for k in range(J)], axis=1)  # [T, J, 4] (x, y, z, w)
    np.testing.assert_allclose(np.linalg.norm(quats, axis=-1), 1.0, atol=1e-6)
    assert (np.sum(quats[1:] * quats[:-1], axis=-1) >= 0).all()  # sign-continuous: LINEAR takes the short way

    world = _world_matrices(doc, channels)
    got = np.stack([world[k][:, :3, 3] for k in range(J)], axis=1)
    ref, ref_rot = forward_kinematics(quat_to_matrix(q), root)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    np.testing.assert_allclose(np.stack([world[k][:, :3, :3] for k in range(J)], axis=1), ref_rot, atol=1e-5)


def test_inverse_bind_matrices_invert_the_bind_pose(tmp_path):
    q, root = _motion(4)
    doc, blob = _load(gltf.write_glb(tmp_path / "m.glb", q, root))
    (skin,) = doc.skins
    ibm = _accessor(doc, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    assert doc.accessors[skin.inverseBindMatrices].type == "MAT4" and len(ibm) == len(skin.joints)
    world = _world_matrices(doc)
    for m, k in zip(ibm, skin.joints):
        np.testing.assert_allclose(m @ world[k], np.eye(4), atol=1e-6)


def test_skinned_body_moves_with_the_skeleton(tmp_path):
    q, root = _motion(12, seed=3)
    doc, blob = _load(gltf.write_glb(tmp_path / "m.glb", q, root))
    (body_node,) = [n for n in doc.nodes if n.skin is not None]
    (prim,) = doc.meshes[body_node.mesh].primitives
    attrs = prim.attributes
    pos, nrm = _accessor(doc, blob, attrs.POSITION), _accessor(doc, blob, attrs.NORMAL)
    joints, weights = _accessor(doc, blob, attrs.JOINTS_0), _accessor(doc, blob, attrs.WEIGHTS_0)
    tri = _accessor(doc, blob, prim.indices).reshape(-1, 3)
    assert pos.dtype == nrm.dtype == np.float32 and tri.dtype in (np.uint16, np.uint32) and tri.max() < len(pos)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
    face_normal = np.cross(pos[tri[:, 1]] - pos[tri[:, 0]], pos[tri[:, 2]] - pos[tri[:, 0]])
    assert (np.einsum("fi,fi->f", face_normal, nrm[tri[:, 0]]) > 0).all()  # counter-clockwise seen from outside
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)

    # Linear blend skinning per the glTF spec, at every keyframe.
    skin = doc.skins[body_node.skin]
    ibm = _accessor(doc, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    world = _world_matrices(doc, _channels(doc, blob))
    joint_mats = np.stack([world[k] @ ibm[i] for i, k in enumerate(skin.joints)], axis=1)  # [T, J, 4, 4]
    blend = np.einsum("vi,tvijk->tvjk", weights, joint_mats[:, joints.astype(int)])
    skinned = np.einsum("tvjk,vk->tvj", blend, np.c_[pos, np.ones(len(pos))])[..., :3]  # [T, V, 3]
    ref, _ = forward_kinematics(quat_to_matrix(q), root)
    for k in range(J):  # every joint has body vertices close by in every frame
        d = np.linalg.norm(skinned - ref[:, k, None], axis=-1).min(axis=1)
        assert d.max() < 0.05, (JOINT_NAMES[k], d.max())
    rest_height = np.ptp(pos[:, 1])
    assert 1.5 < rest_height < 2.0  # an adult-sized body


@pytest.mark.parametrize("colors", [None, "vertex", "face"])
def test_scene_mesh_round_trips(tmp_path, colors):
    room = _room(colors)
    q, root = _motion(6)
    path = gltf.write_glb(tmp_path / "m.glb", q, root, scene_mesh=room, name="walk")
    scene = trimesh.load(path, process=False)
    got = scene.geometry["walk_scene"]
    expected_vertices = 3 * len(room.faces) if colors == "face" else len(room.vertices)
    assert len(got.vertices) == expected_vertices and len(got.faces) == len(room.faces)
    np.testing.assert_allclose(got.bounds, room.bounds, atol=1e-6)
    np.testing.assert_allclose(got.area, room.area, rtol=1e-5)
    assert "walk_body" in scene.geometry

    doc, blob = _load(path)
    (node,) = [n for n in doc.nodes if n.name == "walk_scene"]
    assert node.mesh is not None and node.skin is None and doc.nodes.index(node) in doc.scenes[doc.scene].nodes
    (prim,) = doc.meshes[node.mesh].primitives
    nrm = _accessor(doc, blob, prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
    pbr = doc.materials[prim.material].pbrMetallicRoughness
    if colors is None:
        assert prim.attributes.COLOR_0 is None and pbr.baseColorFactor[:3] != [1.0, 1.0, 1.0]
        return
    linear = _accessor(doc, blob, prim.attributes.COLOR_0).astype(np.float64)
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055) * 255
    src = room.visual.vertex_colors if colors == "vertex" else np.repeat(room.visual.face_colors, 3, axis=0)
    np.testing.assert_allclose(srgb, src[:, :3], atol=0.01)
    assert pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0]


def test_large_scene_mesh_uses_32_bit_indices(tmp_path):
    room = trimesh.creation.icosphere(subdivisions=7)  # 163842 vertices
    q, root = _motion(2)
    path = gltf.write_glb(tmp_path / "m.glb", q, root, scene_mesh=room)
    doc, blob = _load(path)
    (node,) = [n for n in doc.nodes if n.name == "scemos_scene"]
    (prim,) = doc.meshes[node.mesh].primitives
    np.testing.assert_array_equal(_accessor(doc, blob, prim.indices).reshape(-1, 3), room.faces)
    got = trimesh.load(path, process=False).geometry["scemos_scene"]
    assert len(got.vertices) == len(room.vertices)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        pytest.param(
            dict(rotations=np.zeros((5, 21, 4))), r"rotations \[T, 22, 4\].*got \(5, 21, 4\)", id="joint_count"
        ),
        pytest.param(dict(rotations=np.zeros((5, 22, 3))), r"\[T, 22, 3, 3\]", id="rotation_shape"),
        pytest.param(
            dict(root_positions=np.zeros((4, 3))),
            r"root_positions \[T, 3\], got \(5, 22, 4\) and \(4, 3\)",
            id="root_frames",
        ),
        pytest.param(dict(rotations=np.zeros((0, 22, 4)), root_positions=np.zeros((0, 3))), r"T >= 1", id="no_frames"),
        pytest.param(dict(offsets=np.zeros((21, 3))), r"offsets \[22, 3\], got \(21, 3\)", id="offsets"),
        pytest.param(dict(fps=0), r"fps must be a positive number", id="fps"),
        pytest.param(dict(root_positions=np.full((5, 3), np.nan)), r"must be finite", id="nan_root"),
        pytest.param(dict(rotations=np.zeros((5, 22, 4))), r"zero quaternion", id="zero_quaternion"),
        pytest.param(dict(scene_mesh=trimesh.Trimesh()), r"scene_mesh must have triangle faces", id="empty_scene_mesh"),
    ],
)
def test_bad_inputs_raise_clear_errors(tmp_path, change, message):
    q, root = _motion(5)
    args = dict(rotations=q, root_positions=root) | change
    rotations, root_positions = args.pop("rotations"), args.pop("root_positions")
    with pytest.raises(ValueError, match=message):
        gltf.write_glb(tmp_path / "m.glb", rotations, root_positions, **args)
    assert list(tmp_path.iterdir()) == []


def test_scene_mesh_of_another_type_raises(tmp_path):
    with pytest.raises(TypeError, match=r"scene_mesh must be a trimesh.Trimesh or None, got ndarray"):
        gltf.write_glb(tmp_path / "m.glb", *_motion(3), scene_mesh=np.zeros((3, 3)))


def test_failed_write_keeps_the_existing_file(tmp_path, monkeypatch):
    q, root = _motion(5)
    path = gltf.write_glb(tmp_path / "m.glb", q, root)
    before = path.read_bytes()

    def fail_half_way(self, data):
        with open(self, "wb") as f:
            f.write(data[: len(data) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_bytes", fail_half_way)
    with pytest.raises(OSError, match="disk full"):
        gltf.write_glb(path, *_motion(9, seed=5))
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]
