"""A tiny TRUMANS release folder in the exact public layout, with known, injected problems.

Motion is at 30 fps (the importer's default source rate). Segments, in array order:

======  =============  ======  ======================================================================
name    scene number   frames  content / injected problem
======  =============  ======  ======================================================================
segA    3  (train)     195     straight walk, frame_id 0..119 then 125..199: one gap -> 2 runs
segB    3  (train)     90      standing still on the step box; bad frames at rows 10, 11 -> runs
                               [0..9] (7 frames at 20 fps: skipped as short) and [12..89]
segC    75 (val)       90      walk; its Action file is missing
segD    90 (test)      100     walk; its Action file has one malformed line
segE    50 (train)     60      walk in a scene whose mesh file is missing
======  =============  ======  ======================================================================

Scene names carry numbers that disagree with their positions (``scene_list[2]`` is not "scene_003"), so a
test can tell that the importer numbers scenes by position. Scene meshes: an 8 x 8 m floor slab (top at y = 0)
plus a 1 x 1 m step box of height ``STEP_HEIGHT`` centred at ``STEP_CENTER`` (x, z), as OBJ.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import trimesh
from helpers import gait

from scemos_jax import rotations as R
from scemos_jax.data.trumans import SMPLX_PELVIS_REST
from scemos_jax.motion import FPS
from scemos_jax.skeleton import JOINT, NUM_JOINTS, forward_kinematics, standing_pelvis_height

SOURCE_FPS = 30.0
NUM_SCENES = 100
STEP_CENTER = (2.0, 2.0)
STEP_HEIGHT = 0.2
EXTRA_JOINTS = 3  # human_joints has K = 25 columns; only the first 22 are body joints


@dataclasses.dataclass(frozen=True)
class FixtureSegment:
    name: str
    scene_number: int  # 1-based position in scene_list
    frame_ids: np.ndarray  # [n] frame_id of each row
    row_offset: int  # first row in the concatenated arrays
    start: tuple[float, float]  # (x, z) of the pelvis at frame_id 0 (walks)
    heading: float
    speed: float  # m/s (0 for standing)
    pelvis_y: float


@dataclasses.dataclass(frozen=True)
class TrumansFixture:
    root: Path
    scene_list: tuple[str, ...]
    segments: dict[str, FixtureSegment]
    num_frames: int
    bad_rows: tuple[int, ...]
    expected: dict  # ImportReport field -> value the importer must report


def _walk(n_src: int, *, start, heading, speed, seed):
    # gait() runs on the 20 fps clock; scaling its speed by 20/30 gives `speed` m/s on the 30 fps clock (the
    # cadence becomes 1.35 Hz, still a plausible walk).
    return gait(n_src, heading=heading, start=start, speed=speed * FPS / SOURCE_FPS, seed=seed)


def _stand(n_src: int, *, x: float, z: float, floor_y: float):
    t = np.arange(n_src) / SOURCE_FPS
    aa = np.zeros((n_src, NUM_JOINTS, 3), np.float64)
    aa[:, 0, 1] = 0.03 * np.sin(2 * np.pi * 0.3 * t)  # a slow, small sway
    aa[:, JOINT["left_shoulder"], 2] = -1.2
    aa[:, JOINT["right_shoulder"], 2] = 1.2
    q = R.axis_angle_to_quat(aa)
    root = np.tile([x, standing_pelvis_height() + floor_y, z], (n_src, 1))
    pos, _ = forward_kinematics(R.quat_to_matrix(q), root)
    return pos.astype(np.float32), q.astype(np.float32)


def scene_mesh(with_step: bool = True) -> trimesh.Trimesh:
    floor = trimesh.creation.box(extents=(8.0, 0.02, 8.0))
    floor.apply_translation((0.0, -0.01, 0.0))
    if not with_step:
        return floor
    step = trimesh.creation.box(extents=(1.0, STEP_HEIGHT, 1.0))
    step.apply_translation((STEP_CENTER[0], STEP_HEIGHT / 2, STEP_CENTER[1]))
    return trimesh.util.concatenate([floor, step])


def write_trumans_fixture(root, *, seed: int = 0, with_joints: bool = True) -> TrumansFixture:
    """Writes the fixture folder under ``root`` and returns what it contains (see the module docstring)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(NUM_SCENES) + 1
    scene_list = tuple(f"scene_{perm[i]:03d}" for i in range(NUM_SCENES))
    assert scene_list[2] != "scene_003"  # names must not reveal positions

    specs = [  # name, scene number, kind, frames, start, heading, speed
        ("segA", 3, "walk", 200, (-2.5, -3.0), 0.3, 1.0),
        ("segB", 3, "stand", 90, STEP_CENTER, 0.0, 0.0),
        ("segC", 75, "walk", 90, (-1.0, -2.0), -0.5, 0.9),
        ("segD", 90, "walk", 100, (0.5, -2.5), 0.1, 1.1),
        ("segE", 50, "walk", 60, (-2.0, 0.0), 1.0, 1.0),
    ]
    pos_all, q_all, seg_all, fid_all, scene_all = [], [], [], [], []
    segments, row, bad_rows = {}, 0, []
    for k, (name, number, kind, n, start, heading, speed) in enumerate(specs):
        if kind == "walk":
            pos, q = _walk(n, start=start, heading=heading, speed=speed, seed=k)
        else:
            pos, q = _stand(n, x=start[0], z=start[1], floor_y=STEP_HEIGHT)
        fid = np.arange(n)
        if name == "segA":  # the gap: frames 120..124 are absent from the release arrays
            keep = (fid < 120) | (fid >= 125)
            pos, q, fid = pos[keep], q[keep], fid[keep]
        if name == "segB":
            bad_rows += [row + 10, row + 11]
        segments[name] = FixtureSegment(name, number, fid, row, start, heading, speed, float(pos[0, 0, 1]))
        pos_all.append(pos)
        q_all.append(q)
        seg_all += [name] * len(fid)
        fid_all.append(fid)
        scene_all.append(np.full(len(fid), number - 1))
        row += len(fid)

    pos = np.concatenate(pos_all).astype(np.float64)
    q = np.concatenate(q_all).astype(np.float64)
    aa = R.quat_to_axis_angle(q)  # [N, J, 3]
    n_frames = pos.shape[0]
    head = pos[:, JOINT["head"]]
    extra = np.stack([head + rng.normal(0, 0.05, 3) for _ in range(EXTRA_JOINTS)], axis=1)  # jaw, eyes, ...
    arrays = {
        "human_pose.npy": aa[:, 1:].reshape(n_frames, 63).astype(np.float32),
        "human_orient.npy": aa[:, 0].astype(np.float32),
        "human_transl.npy": (pos[:, 0] - SMPLX_PELVIS_REST).astype(np.float32),
        "seg_name.npy": np.asarray(seg_all, dtype=str),
        "frame_id.npy": np.concatenate(fid_all).astype(np.int64),
        "scene_list.npy": np.asarray(scene_list, dtype=str),
        "scene_flag.npy": np.concatenate(scene_all).astype(np.int64),
        "bad_frames.npy": np.asarray(bad_rows, np.int64),
        "object_list.npy": np.asarray(["chair_01", "table_02"], dtype=str),
        "object_flag.npy": np.full((n_frames, 32), -1, np.int64),
        "object_mat.npy": np.tile(np.eye(4, dtype=np.float32), (n_frames, 5, 1, 1)),
    }
    if with_joints:
        arrays["human_joints.npy"] = np.concatenate([pos, extra], axis=1).astype(np.float32)
    arrays["object_flag.npy"][segments["segB"].row_offset : segments["segB"].row_offset + 5, 0] = 0
    for name, a in arrays.items():
        np.save(root / name, a, allow_pickle=False)

    mesh_dir = root / "Scene_mesh"
    mesh_dir.mkdir(exist_ok=True)
    for number in (3, 75, 90):  # scene 50's mesh is deliberately missing
        (mesh_dir / f"{scene_list[number - 1]}.obj").write_text(scene_mesh().export(file_type="obj"))
    (root / "Scene").mkdir(exist_ok=True)  # occupancy grids: not used by the importer

    action = root / "Action"
    action.mkdir(exist_ok=True)
    (action / "segA.txt").write_text(
        "0 59 walk forward\n\n60   119   keep walking\n100 160 walk on\n121 123 pause in the gap\n"
    )
    (action / "segB.txt").write_text("0 89 stand on the step\n")
    # segC.txt missing; segD has a malformed second line and tab-separated fields.
    (action / "segD.txt").write_text("0\t49\twalk to the door\n30 sit down\n50 99 turn around\n")
    (action / "segE.txt").write_text("0 59 walk forward\n")  # shares segA's text, like an augmented segment

    expected = {
        "frames_read": n_frames,
        "frames_dropped_bad": 2,
        "frames_dropped_nonfinite": 0,
        "segments": 5,
        "gaps_found": 1,
        "scene_changes_in_segment": 0,
        "runs": 7,
        "runs_skipped_short": 1,
        "runs_skipped_missing_mesh": 1,
        "runs_skipped_no_split": 0,
        "sequences_per_split": {"train": 3, "val": 1, "test": 1},
        "frames_per_split": {"train": 80 + 50 + 52, "val": 60, "test": 67},
        "scenes_per_split": {"train": 1, "val": 1, "test": 1},
        "missing_action_files": ["segC"],
        "malformed_text_lines": 1,
        "missing_meshes": 1,
        "text_lines": 8,
        "texts_attached": 7,
        "text_lines_unattached": 2,  # segA's "pause in the gap"; segE's line (its scene has no mesh)
        "frames_without_text": 26 + 60,  # segA run 2 after frame 24; all of segC
        "texts_shared_across_segments": 1,
        "fallback_used": not with_joints,
    }
    return TrumansFixture(root, scene_list, segments, n_frames, tuple(bad_rows), expected)
