"""Kinematic motion synthesiser: physical limits on generated sequences over an analytic scene.

The scene is a floor (y = 0) with a platform box and a seat box (surface heights vary per sequence). Every
sequence walks to the platform, steps up, idles, turns, steps down, walks to the seat, sits, idles, stands up
and walks away, with a random body.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from scemos_jax import rotations as R
from scemos_jax.motion import FPS
from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_JOINTS, JOINT, bone_lengths, forward_kinematics
from scemos_jax.synth import motion as S
from scemos_jax.synth.motion.kinematics import _wrap

PLATFORM = (1.8, 3.0, -1.0, 1.0)  # x0, x1, z0, z1
SEAT = (-2.25, -1.75, 0.25, 0.75)  # a 0.5 m seat box centred on (-2, 0.5), front edge at x = -1.75


def box_surface(platform_height: float, seat_height: float):
    """Floor + platform + seat: top-surface height at world (x, z)."""

    def surface(x, z):
        x, z = np.asarray(x, np.float64), np.asarray(z, np.float64)
        h = np.zeros_like(x)
        px0, px1, pz0, pz1 = PLATFORM
        h = np.where((x >= px0) & (x <= px1) & (z >= pz0) & (z <= pz1), platform_height, h)
        sx0, sx1, sz0, sz1 = SEAT
        return np.where((x >= sx0) & (x <= sx1) & (z >= sz0) & (z <= sz1), seat_height, h)

    return surface


def scenario(platform_height: float, seat_height: float, rng: np.random.Generator) -> list:
    seat_pelvis = (-2.05, seat_height + S.SEAT_PELVIS_OFFSET, 0.5)  # 0.3 m behind the front edge, facing +x
    return [
        S.Walk(np.array([[0.0, -2.0], [0.8, -1.0], [1.4, rng.uniform(-0.3, 0.3)]])),
        S.StepUp((2.3, 0.0), platform_height, tag="platform"),
        S.Idle(rng.uniform(0.8, 1.5)),
        S.Turn(-np.pi / 2),
        S.StepDown((1.4, -0.3), 0.0),
        S.Walk(np.array([[1.4, -0.3], [0.0, -1.0], [-0.6, 0.5], [-1.3, 0.5]])),
        S.SitDown(seat_pelvis, np.pi / 2, seat_height, tag="seat"),
        S.Idle(rng.uniform(1.0, 2.0)),
        S.StandUp(),
        S.Walk(np.array([[-1.3, 0.5], [0.0, 1.5]])),
    ]


def make(seed: int):
    rng = np.random.default_rng(seed)
    body = S.BodyParams.sample(rng)
    ph, sh = rng.uniform(0.1, 0.3), rng.uniform(0.38, 0.55)
    surface = box_surface(ph, sh)
    mot = S.synthesize(scenario(ph, sh, rng), body, surface, rng)
    return dict(motion=mot, body=body, surface=surface, platform=ph, seat=sh)


@pytest.fixture(scope="module")
def runs():
    return [make(seed) for seed in range(5)]


def seg(mot, kind, k=0):
    return [g for g in mot.segments if g.kind == kind][k]


def foot_speed(pos):
    """Speed (m/s) of the 4 foot joints [T, 4], differences as in motion.foot_contacts (forward at frame 0)."""
    feet = pos[:, list(FOOT_JOINTS)]
    d = np.concatenate([feet[1:2] - feet[:1], np.diff(feet, axis=0)], 0)
    return np.linalg.norm(d, axis=-1) * FPS


def test_outputs_are_consistent(runs):
    for r in runs:
        m = r["motion"]
        t = m.num_frames
        assert m.positions.shape == (t, 22, 3) and m.rotations.shape == (t, 22, 4) and m.contacts.shape == (t, 4)
        assert m.positions.dtype == np.float32 and m.rotations.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(m.rotations, axis=-1), 1.0, atol=1e-5)
        fk, _ = forward_kinematics(R.quat_to_matrix(m.rotations), m.positions[:, 0], m.offsets)
        assert np.abs(fk - m.positions).max() < 1e-4
        np.testing.assert_allclose(m.offsets, r["body"].offsets(), atol=1e-6)
        assert set(np.unique(m.contacts)) <= {0.0, 1.0}
        # segments tile the sequence in action order
        assert m.segments[0].start == 0 and m.segments[-1].stop == t
        assert all(a.stop == b.start for a, b in zip(m.segments[:-1], m.segments[1:]))
        assert [g.kind for g in m.segments] == [
            "walk", "step_up", "idle", "turn", "step_down", "walk", "sit", "sit_idle", "stand_up", "walk",
        ]  # fmt: skip
        assert seg(m, "step_up").tag == "platform" and seg(m, "sit").tag == "seat"


def test_bone_lengths_constant_and_body_dependent(runs):
    femurs = []
    for r in runs:
        m = r["motion"]
        bl = bone_lengths(m.positions)  # [T, 21]
        assert np.abs(bl - bl[:1]).max() < 1e-5
        np.testing.assert_allclose(bl[0], np.linalg.norm(m.offsets[1:], axis=-1), atol=1e-5)
        femurs.append(bl[0, JOINT["left_knee"] - 1])
    femurs = np.array(femurs)
    assert femurs.max() / femurs.min() > 1.03  # bodies differ
    a, b = S.BodyParams.sample(np.random.default_rng(1)), S.BodyParams.sample(np.random.default_rng(2))
    assert np.abs(a.offsets() - b.offsets()).max() > 0.005
    assert 0.9 <= a.height_scale <= 1.1 and 0.8 <= a.walk_speed <= 1.5


def test_planted_feet_do_not_slide(runs):
    for r in runs:
        m = r["motion"]
        speed = foot_speed(m.positions)
        on = m.contacts > 0.5
        assert on.mean() > 0.5
        assert speed[on].mean() < 0.02
        for c in range(4):
            assert speed[:, c][on[:, c]].mean() < 0.03


def test_no_joint_below_the_supporting_surface(runs):
    for r in runs:
        m = r["motion"]
        p = m.positions
        top = r["surface"](p[..., 0], p[..., 2])
        assert (top - p[..., 1]).max() < 0.01
        np.testing.assert_allclose(m.support, r["surface"](p[:, FOOT_JOINTS, 0], p[:, FOOT_JOINTS, 2]), atol=1e-6)


def test_motion_is_smooth(runs):
    for r in runs:
        p = r["motion"].positions
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1)  # [T-1, J] metres per frame
        # the swing foot of a 1.5 m/s walk peaks near 5 m/s (0.25 m per frame at 20 fps)
        assert step.max() < 0.3
        assert step[:, 0].max() < 0.1  # pelvis
        acc = np.linalg.norm(np.diff(p, 2, axis=0), axis=-1)
        assert acc.max() < 0.3


def test_seated_pelvis_tracks_seat_height(runs):
    seat_h, pelvis_y = [], []
    for r in runs:
        m = r["motion"]
        g = seg(m, "sit_idle")
        sl = slice(g.start, g.stop)
        assert m.seated[sl].all() and not m.seated[: seg(m, "sit").start].any()
        p = m.positions[sl, 0]
        # on the seat: pelvis over the seat box at seat height + SEAT_PELVIS_OFFSET
        np.testing.assert_allclose(r["surface"](p[:, 0], p[:, 2]), r["seat"])
        np.testing.assert_allclose(p[:, 1], r["seat"] + S.SEAT_PELVIS_OFFSET, atol=1e-4)
        # knees bent, feet planted on the floor in front
        assert (m.contacts[sl] == 1).all()
        assert np.abs(m.positions[sl][:, list(FOOT_JOINTS[:2]), 1] - ANKLE_HEIGHT).max() < 1e-4
        seat_h.append(r["seat"])
        pelvis_y.append(p[:, 1].mean())
        # hands rest on the thighs
        for wrist, hip, knee in (("left_wrist", "left_hip", "left_knee"), ("right_wrist", "right_hip", "right_knee")):
            w, a, b = (m.positions[sl, JOINT[n]] for n in (wrist, hip, knee))
            mid = a + 0.45 * (b - a)
            assert np.linalg.norm(w - mid, axis=-1).max() < 0.12
    assert np.corrcoef(seat_h, pelvis_y)[0, 1] > 0.9


def test_stance_feet_track_step_heights(runs):
    heights, feet, rise = [], [], []
    for r in runs:
        m = r["motion"]
        up, idle = seg(m, "step_up"), seg(m, "idle")
        sl = slice(idle.start, idle.stop)  # standing on the platform
        planted = m.contacts[sl, :2] > 0.5
        ankle_y = m.positions[sl][:, list(FOOT_JOINTS[:2]), 1]
        assert planted.all()
        heights.append(r["platform"])
        feet.append(float(ankle_y.mean() - ANKLE_HEIGHT))
        np.testing.assert_allclose(ankle_y - ANKLE_HEIGHT, r["platform"], atol=1e-4)
        rise.append(m.positions[sl, 0, 1].mean() - m.positions[up.start, 0, 1])
    assert np.corrcoef(heights, feet)[0, 1] > 0.9
    assert np.corrcoef(heights, rise)[0, 1] > 0.9  # the pelvis rises with the step


def test_walk_follows_the_path(runs):
    for r in runs:
        m, body = r["motion"], r["body"]
        g = seg(m, "walk", 2)
        pel = m.positions[g.start : g.stop, 0]
        np.testing.assert_allclose(pel[-1, [0, 2]], [0.0, 1.5], atol=0.03)
        heading = R.heading_of(R.quat_to_matrix(m.rotations[g.start : g.stop, 0]))
        v = np.gradient(pel[:, [0, 2]], axis=0) * FPS
        speed = np.linalg.norm(v, axis=-1)
        moving = speed > 0.6 * body.walk_speed
        assert moving.mean() > 0.3
        v_dir = np.arctan2(v[:, 0], v[:, 1])
        assert np.abs(_wrap(heading - v_dir))[moving].max() < 0.35
        assert 0.75 * body.walk_speed < np.percentile(speed, 90) < 1.3 * body.walk_speed
        # alternating footfalls: left and right ankles take turns to leave the ground
        off = m.contacts[g.start : g.stop, :2] < 0.5
        lifts = [np.flatnonzero(off[:, k] & ~np.concatenate([[False], off[:-1, k]])) for k in (0, 1)]
        assert min(len(lifts[0]), len(lifts[1])) >= 2
        events = sorted([(t, 0) for t in lifts[0]] + [(t, 1) for t in lifts[1]])
        sides = [s for _, s in events]
        assert sum(a == b for a, b in itertools.pairwise(sides)) <= 1


def test_arms_swing_while_walking(runs):
    m = runs[0]["motion"]
    g = seg(m, "walk", 1)
    sl = slice(g.start, g.stop)
    heading = R.heading_of(R.quat_to_matrix(m.rotations[sl, 0]))
    fwd = np.stack([np.sin(heading), np.cos(heading)], -1)
    rel = m.positions[sl, JOINT["left_wrist"]][:, [0, 2]] - m.positions[sl, 0][:, [0, 2]]
    along = np.sum(rel * fwd, -1)
    assert along.max() - along.min() > 0.08
    # opposite to the left leg: the left wrist is forward when the right ankle is
    ankle = np.sum((m.positions[sl, JOINT["right_ankle"]][:, [0, 2]] - m.positions[sl, 0][:, [0, 2]]) * fwd, -1)
    assert np.corrcoef(along, ankle)[0, 1] > 0.3


def test_idle_and_turn_keep_feet_planted(runs):
    for r in runs:
        m = r["motion"]
        g = seg(m, "idle")
        sl = slice(g.start, g.stop)
        assert (m.contacts[sl] == 1).all()
        assert foot_speed(m.positions)[sl].max() < 1e-3
        breath = m.positions[sl, JOINT["head"]] - m.positions[sl, 0]
        assert 1e-4 < np.ptp(breath, axis=0).max() < 0.1
        t = seg(m, "turn")
        end = R.heading_of(R.quat_to_matrix(m.rotations[t.stop - 1, 0]))
        assert abs(_wrap(end + np.pi / 2)) < 0.05
        c = m.contacts[t.start : t.stop, :2]
        assert (np.diff(c, axis=0) != 0).sum() >= 4  # re-planting steps
        pel = m.positions[t.start : t.stop, 0, [0, 2]]
        assert np.linalg.norm(pel - pel[0], axis=-1).max() < 0.1  # on the spot


def test_deterministic_from_the_rng():
    a, b, c = make(7), make(7), make(8)
    for k in ("positions", "rotations", "contacts", "offsets", "support", "seated"):
        np.testing.assert_array_equal(getattr(a["motion"], k), getattr(b["motion"], k))
    assert a["motion"].segments == b["motion"].segments
    assert a["motion"].num_frames != c["motion"].num_frames or not np.array_equal(
        a["motion"].positions, c["motion"].positions
    )


def test_bad_actions_raise_clear_errors():
    surface = box_surface(0.2, 0.45)
    rng = np.random.default_rng(0)
    body = S.BodyParams()
    with pytest.raises(ValueError, match=r"actions\[0\] \(StandUp\).*not seated"):
        S.synthesize([S.StandUp()], body, surface, rng, start=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="start"):
        S.synthesize([S.Idle(1.0)], body, surface, rng)
    with pytest.raises(ValueError, match=r"actions\[1\] \(StepUp\).*not the given height"):
        S.synthesize([S.Walk(np.array([[0.0, 0.0], [1.4, 0.0]])), S.StepUp((2.3, 0.0), 0.5)], body, surface, rng)
    with pytest.raises(ValueError, match=r"actions\[0\] \(Walk\).*path_xz"):
        S.synthesize([S.Walk(np.zeros((3, 3)))], body, surface, rng)
    seat = (-2.05, 0.55, 0.5)
    with pytest.raises(ValueError, match=r"actions\[1\] \(Walk\).*seated"):
        S.synthesize([S.SitDown(seat, np.pi / 2, 0.45), S.Walk(np.zeros((2, 2)))], body, surface, rng,
                     start=(-1.3, 0.5, -np.pi / 2))  # fmt: skip
    with pytest.raises(ValueError, match="too high"):
        tall = box_surface(0.2, 1.0)
        S.synthesize([S.SitDown((-2.05, 1.1, 0.5), np.pi / 2, 1.0)], body, tall, rng, start=(-1.3, 0.5, 0.0))


def test_motion_stats_screen_sequences(runs):
    r = runs[0]
    m = r["motion"]
    st = S.motion_stats(m, r["surface"])
    assert st["fk_error"] < 1e-4 and st["bone_drift"] < 1e-5
    assert st["penetration"] < 0.01 and st["contact_speed"] < 0.02 and 0.05 < st["max_step"] < 0.3
    # seated hips are the closest joints to their surface (about 1 cm above the seat)
    assert -0.02 < st["penetration"] < 0
    raised = S.motion_stats(m, lambda x, z: r["surface"](x, z) + 0.5)
    assert abs(raised["penetration"] - (st["penetration"] + 0.5)) < 1e-6
    # surfaces above max_support (walls) are ignored
    assert S.motion_stats(m, lambda x, z: np.full_like(x, 2.5))["penetration"] < 0
