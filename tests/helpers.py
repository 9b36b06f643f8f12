"""Small motion and dataset builders shared by the tests (independent of the synthetic world)."""

from __future__ import annotations

import numpy as np
import trimesh

from scemos_jax import rotations as R
from scemos_jax.data.format import DatasetWriter
from scemos_jax.motion import FPS, foot_contacts
from scemos_jax.scene.meta import SceneMeta
from scemos_jax.skeleton import JOINT, NUM_JOINTS, forward_kinematics, standing_pelvis_height


def gait(num_frames: int, *, heading: float = 0.0, start=(0.0, 0.0), speed: float = 1.0, seed: int = 0):
    """A simple straight walk by FK: returns world positions [T, J, 3], local quaternions [T, J, 4]."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / FPS
    phase = 2 * np.pi * 0.9 * t + rng.uniform(0, 2 * np.pi)
    aa = np.zeros((num_frames, NUM_JOINTS, 3), np.float32)
    aa[:, 0, 1] = heading + 0.05 * np.sin(phase)  # root yaw with a little sway
    aa[:, JOINT["left_hip"], 0] = 0.4 * np.sin(phase)
    aa[:, JOINT["right_hip"], 0] = -0.4 * np.sin(phase)
    aa[:, JOINT["left_knee"], 0] = 0.5 * np.maximum(0, np.sin(phase + 1.0))
    aa[:, JOINT["right_knee"], 0] = 0.5 * np.maximum(0, -np.sin(phase + 1.0))
    aa[:, JOINT["left_shoulder"], 2] = -1.2
    aa[:, JOINT["right_shoulder"], 2] = 1.2
    aa[:, JOINT["spine1"], 0] = 0.05 * np.sin(2 * phase)
    q = R.axis_angle_to_quat(aa).astype(np.float32)
    dist = speed * t
    root = np.stack(
        [
            start[0] + np.sin(heading) * dist,
            np.full_like(t, standing_pelvis_height() - 0.02),
            start[1] + np.cos(heading) * dist,
        ],
        axis=-1,
    ).astype(np.float32)
    pos, _ = forward_kinematics(R.quat_to_matrix(q), root)
    return pos.astype(np.float32), q


def floor_scene(scene_id: str, size: float = 8.0) -> tuple[SceneMeta, bytes]:
    half = size / 2
    floor = trimesh.creation.box(extents=(size, 0.02, size))
    floor.apply_translation((0, -0.01, 0))
    meta = SceneMeta(
        id=scene_id, mesh="", floor_min=(-half, -half), floor_max=(half, half), wall_height=2.5, objects=()
    )
    return meta, floor.export(file_type="ply")


def write_walk_dataset(
    path, *, scenes=("s_train", "s_val", "s_test"), per_scene: int = 2, frames: int = 200, seed: int = 0
):
    """A dataset of straight walks on flat floors: one scene per split."""
    w = DatasetWriter(path, name="walks", source="test", overwrite=True)
    rng = np.random.default_rng(seed)
    for scene, split in zip(scenes, ("train", "val", "test")):
        meta, mesh = floor_scene(scene)
        w.add_scene(meta, mesh, split)
        for k in range(per_scene):
            pos, q = gait(frames, heading=rng.uniform(-np.pi, np.pi), start=rng.uniform(-1, 1, 2), seed=k)
            texts = [(0, frames // 2, f"walk forward {k}"), (frames // 2, frames, "keep walking")]
            w.add_sequence(
                f"{scene}_{k}", scene=scene, split=split, positions=pos, rotations=q,
                contacts=foot_contacts(pos), texts=texts,
            )  # fmt: skip
    return w.finish()
