"""TRUMANS importer: resampling, slerp, texts, splits, contacts and the report, on a fixture in the release layout."""

import shutil

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation, Slerp
from trumans_fixture import SOURCE_FPS, STEP_CENTER, STEP_HEIGHT, scene_mesh, write_trumans_fixture

from scemos_jax import rotations as R
from scemos_jax.data.format import load_dataset
from scemos_jax.data.trumans import (
    ActionLine,
    TrumansError,
    import_trumans,
    import_trumans_main,
    parse_action_file,
    resample_length,
    resample_positions,
    resample_rotations,
    scene_split,
    slerp,
    spans_for_run,
    support_heights,
)
from scemos_jax.data.windows import WindowLoader
from scemos_jax.motion import foot_contacts
from scemos_jax.skeleton import FOOT_JOINTS


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    base = tmp_path_factory.mktemp("trumans")
    fx = write_trumans_fixture(base / "src")
    report = import_trumans(fx.root, base / "out", progress=False)
    return fx, report, load_dataset(base / "out")


def _seq(ds, seq_id):
    i = [s.id for s in ds.sequences].index(seq_id)
    return ds.sequences[i], ds.sequence_arrays(i)


def _same_rotation(a, b):
    """Max rotation angle (rad) between unit quaternions a and b [..., 4], either sign (chord form: exact
    near zero, unlike arccos of the dot product)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    chord = np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return float(np.max(4 * np.arcsin(np.clip(chord / 2, 0.0, 1.0))))


# ----------------------------------------------------------------------------------------------- numerics


def test_slerp_matches_scipy():
    rng = np.random.default_rng(0)
    q0 = R.axis_angle_to_quat(rng.normal(size=(64, 3)) * 1.5)
    q1 = R.axis_angle_to_quat(rng.normal(size=(64, 3)) * 1.5)
    q1[::3] *= -1  # opposite hemispheres must take the short arc
    q1[5] = q0[5] * (1 + 1e-12)  # identical pair: the lerp fallback
    t = rng.uniform(size=64)
    t[:2] = (0.0, 1.0)
    ours = slerp(q0, q1, t)
    for i in range(64):
        key = Rotation.from_quat(np.stack([q0[i], q1[i]])[:, [1, 2, 3, 0]])
        ref = Slerp([0.0, 1.0], key)([t[i]]).as_quat()[0][[3, 0, 1, 2]]
        assert _same_rotation(ours[i], ref) < 1e-7
    np.testing.assert_allclose(np.linalg.norm(ours, axis=-1), 1.0, atol=1e-12)


def test_resample_length_and_linear_positions_are_exact():
    for n, fps, expected in ((121, 30.0, 81), (120, 30.0, 80), (1, 30.0, 1), (50, 20.0, 50), (61, 60.0, 21)):
        assert resample_length(n, fps) == expected
    n = 121
    t_src = np.arange(n) / SOURCE_FPS
    x = np.stack([0.3 + 1.2 * t_src, np.full(n, 0.9), -1.0 - 0.7 * t_src], axis=-1)  # linear root path
    y = resample_positions(x, SOURCE_FPS)
    t_out = np.arange(81) / 20.0
    ref = np.stack([0.3 + 1.2 * t_out, np.full(81, 0.9), -1.0 - 0.7 * t_out], axis=-1)
    assert y.shape == (81, 3)
    assert np.abs(y - ref).max() < 1e-9


def test_resample_rotations_constant_rate_is_exact():
    n, w = 90, 2.5  # rad/s about a fixed axis: slerp of neighbours is exact
    axis = np.array([0.3, 0.9, -0.3]) / np.linalg.norm([0.3, 0.9, -0.3])
    q = R.axis_angle_to_quat(axis * (w * np.arange(n) / SOURCE_FPS)[:, None])
    out = resample_rotations(q[:, None], SOURCE_FPS)  # [T, 1, 4]
    t_out = np.arange(resample_length(n, SOURCE_FPS)) / 20.0
    ref = R.axis_angle_to_quat(axis * (w * t_out)[:, None])
    assert out.shape == (60, 1, 4)
    assert _same_rotation(out[:, 0], ref) < 1e-7


def test_scene_split_boundaries():
    assert [scene_split(n) for n in (1, 70, 71, 80, 81, 100)] == ["train", "train", "val", "val", "test", "test"]
    assert scene_split(101) is None and scene_split(0) is None


def test_support_heights_step_top_and_floor():
    mesh = scene_mesh()
    pts = np.array([[STEP_CENTER[0], STEP_HEIGHT + 0.08, STEP_CENTER[1]], [-1.0, 0.09, 0.5], [9.0, 0.1, 9.0]])
    np.testing.assert_allclose(support_heights(mesh, pts), [STEP_HEIGHT, 0.0, 0.0], atol=1e-5)
    # a surface more than `above` over the point is not its support: a foot tucked under a seat (top 0.45 m)
    # stands on the floor, unless the rays start above the seat
    seat = trimesh.creation.box(extents=(0.5, 0.05, 0.5))
    seat.apply_translation((-1.0, 0.425, 0.5))
    room = trimesh.util.concatenate([mesh, seat])
    foot = np.array([[-1.0, 0.1, 0.5]])
    assert support_heights(room, foot, above=0.25)[0] == pytest.approx(0.0, abs=1e-6)
    assert support_heights(room, foot, above=0.5)[0] == pytest.approx(0.45, abs=1e-6)


# ----------------------------------------------------------------------------------------------- texts


def test_parse_action_file_tolerates_spacing_and_reports_lines(tmp_path):
    f = tmp_path / "seg.txt"
    f.write_text("  3   10   walk   to the  door \n\n5 x jump\n7 2 backwards\n12 20\n4\t9\tsit\n")
    lines, bad = parse_action_file(f)
    assert lines == [ActionLine(3, 10, "walk to the door", 1), ActionLine(4, 9, "sit", 6)]
    assert [b.split(": ")[0] for b in bad] == [f"{f}:3", f"{f}:4", f"{f}:5"]


def test_spans_convert_to_20fps_ranges():
    lines = [ActionLine(0, 59, "a", 1), ActionLine(60, 119, "b", 2), ActionLine(100, 160, "c", 3)]
    # run of frames 0..119 (80 frames at 20 fps): adjacent source spans stay adjacent
    assert spans_for_run(lines, 0, 80, 30.0) == [(0, 40, "a", 1), (40, 80, "b", 2), (67, 80, "c", 3)]
    # a run starting at frame 125: spans are shifted and clipped; 'a' and 'b' end before it
    assert spans_for_run(lines, 125, 50, 30.0) == [(0, 24, "c", 3)]
    # exclusive ends: [60, 120) at 30 fps is [40, 80) at 20 fps
    assert spans_for_run([ActionLine(60, 120, "b", 1)], 0, 80, 30.0, end_inclusive=False) == [(40, 80, "b", 1)]


def test_texts_attached_to_sequences(imported):
    _, _, ds = imported
    got = {s.id: [(t.start, t.end, t.text) for t in s.texts] for s in ds.sequences}
    assert got == {
        "segA_0": [(0, 40, "walk forward"), (40, 80, "keep walking"), (67, 80, "walk on")],
        "segA_1": [(0, 24, "walk on")],
        "segB_1": [(0, 52, "stand on the step")],
        "segC_0": [],
        "segD_0": [(0, 34, "walk to the door"), (34, 67, "turn around")],
    }


# ----------------------------------------------------------------------------------------------- import


def test_report_counts_exactly_the_injected_problems(imported):
    fx, report, _ = imported
    for key, value in fx.expected.items():
        got = getattr(report, key)
        if key in ("malformed_text_lines", "missing_meshes"):
            got = len(got)
        assert got == value, key
    assert "segD.txt:2" in report.malformed_text_lines[0]
    assert fx.scene_list[49] in report.missing_meshes[0]
    text = report.to_text()
    assert "missing Action files        1 (segC)" in text and "gaps in frame_id            1" in text


def test_splits_follow_scene_positions_not_names(imported):
    fx, _, ds = imported
    split = {s.id: s.split for s in ds.sequences}
    assert split == {"segA_0": "train", "segA_1": "train", "segB_1": "train", "segC_0": "val", "segD_0": "test"}
    scene = {s.id: s.scene for s in ds.sequences}
    assert scene["segA_0"] == fx.scene_list[2] and scene["segC_0"] == fx.scene_list[74]
    assert scene["segD_0"] == fx.scene_list[89]
    assert {s.id: s.split for s in ds.scenes} == {fx.scene_list[2]: "train", fx.scene_list[74]: "val",
                                                  fx.scene_list[89]: "test"}  # fmt: skip
    assert ds.info["scenes"][fx.scene_list[74]]["number"] == 75


def test_positions_and_rotations_match_the_source(imported):
    fx, _, ds = imported
    seg = fx.segments["segA"]
    src_joints = np.load(fx.root / "human_joints.npy")[seg.row_offset : seg.row_offset + len(seg.frame_ids)]
    src_aa = np.concatenate(
        [np.load(fx.root / "human_orient.npy")[:, None], np.load(fx.root / "human_pose.npy").reshape(-1, 21, 3)], 1
    )[seg.row_offset : seg.row_offset + len(seg.frame_ids)]
    src_q = R.axis_angle_to_quat(src_aa.astype(np.float64))
    direction = np.array([np.sin(seg.heading), 0.0, np.cos(seg.heading)])
    origin = np.array([seg.start[0], seg.pelvis_y, seg.start[1]])
    for seq_id, first_frame, first_row in (("segA_0", 0, 0), ("segA_1", 125, 120)):
        info, arr = _seq(ds, seq_id)
        t = first_frame / SOURCE_FPS + np.arange(info.length) / 20.0
        root = origin + direction * seg.speed * t[:, None]  # the source root moves linearly
        assert np.abs(arr["translation"] - root).max() < 1e-3
        # even output frames fall on source frames (1.5 k): positions and rotations are the source's
        k = np.arange(0, info.length, 2)
        rows = first_row + (3 * k) // 2
        assert np.abs(arr["positions"][k] - src_joints[rows, :22]).max() < 1e-5
        assert _same_rotation(arr["rotations"][k], src_q[rows]) < 1e-4
        # odd frames are half-way between two source frames: slerp midpoints
        k = np.arange(1, info.length, 2)
        rows = first_row + (3 * k) // 2
        mid = slerp(src_q[rows], src_q[rows + 1], 0.5)
        assert _same_rotation(arr["rotations"][k], mid) < 1e-4


def test_contacts_use_the_step_top(imported):
    _, _, ds = imported
    info, arr = _seq(ds, "segB_1")  # standing still on the 0.2 m step
    assert arr["contacts"].shape == (info.length, 4)
    assert (arr["contacts"] == 1).all()
    feet = arr["positions"][:, np.asarray(FOOT_JOINTS)]
    assert feet[..., 1].min() > STEP_HEIGHT  # the feet really are over the step top ...
    assert (foot_contacts(arr["positions"]) == 0).all()  # ... so heights from the floor would give no contact
    _, walk = _seq(ds, "segA_0")  # away from the step the support is the floor slab's top, y = 0
    np.testing.assert_array_equal(walk["contacts"], foot_contacts(walk["positions"]).astype(np.uint8))


def test_output_loads_and_gives_windows(imported):
    fx, _, ds = imported
    assert ds.fps == 20 and ds.num_frames == sum(fx.expected["frames_per_split"].values())
    meta = ds.scene_meta(fx.scene_list[2])
    assert meta.floor_min == pytest.approx((-4.0, -4.0)) and meta.floor_max == pytest.approx((4.0, 4.0))
    assert meta.wall_height == pytest.approx(STEP_HEIGHT + 0.02) and meta.objects == ()
    assert (
        ds.scene_mesh_path(fx.scene_list[2]).read_bytes()
        == (fx.root / "Scene_mesh" / f"{fx.scene_list[2]}.obj").read_bytes()
    )
    loader = WindowLoader(ds, "train", batch_size=1, shuffle=False, repeat=False)
    batches = list(loader)
    assert len(batches) == 1  # only segA_0 is 80 frames long
    b = batches[0]
    assert b["features"].shape == (1, 80, 268) and np.isfinite(b["features"]).all()
    seg = fx.segments["segA"]
    np.testing.assert_allclose(b["start"][0, :2], seg.start, atol=1e-3)
    assert abs(b["start"][0, 2] - seg.heading) < 0.06  # heading plus the gait's small yaw sway
    assert ds.texts[b["text"][0]] in ("walk forward", "keep walking")


def test_fk_fallback_without_joints(tmp_path, imported):
    _, _, ds_joints = imported
    fx = write_trumans_fixture(tmp_path / "src", with_joints=False)
    report = import_trumans(fx.root, tmp_path / "out", progress=False)
    assert report.fallback_used and "forward kinematics" in report.positions_source
    assert "[FALLBACK]" in report.to_text()
    ds = load_dataset(tmp_path / "out")
    assert [s.id for s in ds.sequences] == [s.id for s in ds_joints.sequences]
    diff = np.abs(np.asarray(ds.positions) - np.asarray(ds_joints.positions))
    assert diff.max() < 0.01  # FK of slerped rotations vs linearly interpolated joints
    even = np.concatenate([np.arange(s.offset, s.offset + s.length, 2) for s in ds.sequences])
    assert diff[even].max() < 1e-4  # at source frames they agree


@pytest.mark.parametrize(
    "name, corrupt, match",
    [
        ("human_transl.npy", lambda a: a[:-1], "human_transl.npy: has"),
        ("scene_flag.npy", lambda a: a + 100, "scene_flag.npy: values must index"),
        ("human_pose.npy", lambda a: a[:, :60], "human_pose.npy: expected shape"),
        ("frame_id.npy", lambda a: a.astype(np.float32) + 0.5, "frame_id.npy: expected integers"),
        ("bad_frames.npy", lambda a: a + 10_000, "bad_frames.npy: frame indices"),
        ("seg_name.npy", None, "seg_name.npy: required file missing"),
    ],
)
def test_corrupted_input_names_the_file(tmp_path, name, corrupt, match):
    fx = write_trumans_fixture(tmp_path / "src")
    f = fx.root / name
    if corrupt is None:
        f.unlink()
    else:
        np.save(f, corrupt(np.load(f)), allow_pickle=False)
    with pytest.raises(TrumansError, match=match):
        import_trumans(fx.root, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_main_prints_report_and_exit_codes(tmp_path, capsys):
    fx = write_trumans_fixture(tmp_path / "src")
    shutil.rmtree(fx.root / "Action")  # every Action file missing: still imports, without texts
    assert import_trumans_main(fx.root, tmp_path / "out", 30.0, False) == 0
    out = capsys.readouterr().out
    assert "missing Action files        5" in out and "sequences written           5" in out
    assert import_trumans_main(fx.root, tmp_path / "out", 30.0, False) == 1  # exists, no overwrite
    assert "exists" in capsys.readouterr().err
    assert import_trumans_main(fx.root, tmp_path / "out2", -1.0, False) == 1
