"""Generation metrics (HumanML3D embedding metrics, EDGE's PFC, skating, scene/goal) on hand-computed cases."""

import numpy as np
import pytest
import scipy.stats

from scemos_jax.evaluation import generation_metrics as gm
from scemos_jax.evaluation.generation_metrics import (
    diversity,
    foot_skating,
    footprint_distance,
    frechet_distance,
    goal_accuracy,
    matching_score,
    pfc,
    pfc_score,
    r_precision,
    repeated,
    scene_violation_frames,
    scene_violations,
)
from scemos_jax.skeleton import FOOT_JOINTS, JOINT, rest_positions, standing_pelvis_height

T = 10
FPS = 20


def standing(frames=T, lift=0.0):
    """Rest pose [frames, J, 3] with its soles on y = 0 (pelvis at the standing height), raised by ``lift``."""
    rest = rest_positions().astype(np.float64)
    rest[:, 1] += standing_pelvis_height() + lift
    return np.repeat(rest[None], frames, axis=0)


def translated(path):
    """The standing body moved rigidly along ``path`` [frames, 3] (world offsets, metres)."""
    path = np.asarray(path, np.float64)
    return standing(len(path)) + path[:, None, :]


def whitened(rng, n, d):
    """n points in d dims whose sample mean is exactly 0 and ``np.cov`` exactly the identity."""
    x = rng.normal(size=(n, d))
    x -= x.mean(axis=0)
    return x @ np.linalg.inv(np.linalg.cholesky(np.cov(x, rowvar=False))).T


# ----------------------------------------------------------------------------------------------- FID


def test_fid_self_shift_and_errors():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 8)) @ rng.normal(size=(8, 8))  # correlated
    assert frechet_distance(a, a) == pytest.approx(0.0, abs=1e-6)
    shift = np.array([0.5, -1.0, 0.0, 2.0, 0.0, 0.0, 0.3, 0.0])
    assert frechet_distance(a, a + shift) == pytest.approx(float(shift @ shift), abs=1e-6)
    assert frechet_distance(a, a + 2 * shift) > frechet_distance(a, a + shift)
    with pytest.raises(ValueError, match="at least 2 rows"):
        frechet_distance(a[:1], a)
    with pytest.raises(ValueError, match="sizes differ"):
        frechet_distance(a, a[:, :4])


def test_fid_diagonal_closed_form():
    rng = np.random.default_rng(1)
    var1, var2 = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 0.25])
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    a = whitened(rng, 300, 3) * np.sqrt(var1) + mu1
    b = whitened(rng, 200, 3) * np.sqrt(var2) + mu2
    # diagonal Gaussians: ||mu1 - mu2||^2 + sum (sqrt(v1) - sqrt(v2))^2 = 5 + (4 + 1 + 0) = 10
    expected = float(((mu1 - mu2) ** 2).sum() + ((np.sqrt(var1) - np.sqrt(var2)) ** 2).sum())
    assert expected == pytest.approx(10.0)
    assert frechet_distance(a, b) == pytest.approx(expected, abs=1e-8)


def test_fid_singular_fallback_and_imaginary(monkeypatch):
    rng = np.random.default_rng(2)
    few = rng.normal(size=(3, 10))  # 3 rows in 10 dims: singular covariances
    assert frechet_distance(few, few) == pytest.approx(0.0, abs=1e-4)
    calls = []
    real_sqrtm = gm.scipy.linalg.sqrtm

    def nan_first(m):
        calls.append(m)
        return np.full_like(m, np.nan) if len(calls) == 1 else real_sqrtm(m)

    monkeypatch.setattr(gm.scipy.linalg, "sqrtm", nan_first)
    a = rng.normal(size=(50, 2))
    s = np.cov(a, rowvar=False)
    assert frechet_distance(a, a, eps=0.1) == pytest.approx(
        2 * np.trace(s) - 2 * np.trace(real_sqrtm((s + 0.1 * np.eye(2)) @ (s + 0.1 * np.eye(2)))), abs=1e-9
    )
    assert len(calls) == 2
    np.testing.assert_allclose(calls[1], (s + 0.1 * np.eye(2)) @ (s + 0.1 * np.eye(2)))
    monkeypatch.setattr(gm.scipy.linalg, "sqrtm", lambda m: real_sqrtm(m) + 1j * np.eye(len(m)))
    with pytest.raises(ValueError, match="imaginary component"):
        frechet_distance(a, a)
    monkeypatch.setattr(gm.scipy.linalg, "sqrtm", lambda m: real_sqrtm(m) + 1e-6j * np.eye(len(m)))
    assert frechet_distance(a, a) == pytest.approx(0.0, abs=1e-6)  # a negligible imaginary part is dropped


# ----------------------------------------------------------------------------------------------- diversity


def test_diversity_known_configurations():
    same = np.ones((400, 5))
    assert diversity(same, rng=np.random.default_rng(0)) == 0.0
    # two clusters 3 apart, half the rows each: every pair is 0 or 3 apart, and a pair straddles the two with
    # probability 1/2, so the expected diversity is 1.5
    two = np.zeros((1000, 4))
    two[500:, 0] = 3.0
    r = repeated(lambda rng: diversity(two, rng=rng), repeats=40, seed=0)
    assert r["value"]["mean"] == pytest.approx(1.5, abs=0.05)
    assert 0 < r["value"]["conf95"] < 0.05
    # the draw is HumanML3D's: two index sets of num_pairs without replacement, from the same generator
    emb = np.random.default_rng(3).normal(size=(50, 3))
    g = np.random.default_rng(7)
    i, j = g.choice(50, 20, replace=False), g.choice(50, 20, replace=False)
    assert diversity(emb, 20, np.random.default_rng(7)) == pytest.approx(np.linalg.norm(emb[i] - emb[j], axis=1).mean())


def test_diversity_fewer_rows_than_pairs():
    # 2 rows, 300 pairs requested: 2 pairs, both index sets permutations of the rows: equal (0) or swapped (5)
    emb = np.array([[0.0, 0.0], [3.0, 4.0]])
    values = {diversity(emb, 300, np.random.default_rng(s)) for s in range(20)}
    assert values == {0.0, 5.0}
    # N < num_pairs uses exactly N pairs
    emb3 = np.random.default_rng(4).normal(size=(7, 2))
    for s in range(5):
        assert diversity(emb3, 300, np.random.default_rng(s)) == diversity(emb3, 7, np.random.default_rng(s))


# ----------------------------------------------------------------------------------------------- R-precision


def test_r_precision_identical_evaluator_is_perfect():
    emb = np.random.default_rng(0).normal(size=(100, 16))
    r = r_precision(emb, emb, np.arange(100), rng=np.random.default_rng(0))
    assert r == {"top1": 1.0, "top2": 1.0, "top3": 1.0, "pool_size": 32}


def test_r_precision_random_is_chance():
    rng = np.random.default_rng(1)
    ids = np.arange(2000) % 200  # 200 distinct texts, each 10 times
    motion = rng.normal(size=(2000, 8))
    text = rng.normal(size=(200, 8))[ids]
    r = r_precision(motion, text, ids, rng=np.random.default_rng(2))
    assert r["pool_size"] == 32
    assert abs(r["top1"] - 1 / 32) < 0.015
    assert abs(r["top2"] - 2 / 32) < 0.025
    assert abs(r["top3"] - 3 / 32) < 0.03


def test_r_precision_ties_do_not_score():
    same = np.zeros((64, 4))
    r = r_precision(same, same, np.arange(64), rng=np.random.default_rng(0))
    assert r["top1"] == 0.0 and r["top3"] == 0.0
    # with k >= the pool size everything is within the top k, ties or not
    r5 = r_precision(same[:5], same[:5], np.arange(5), top_k=5, rng=np.random.default_rng(0))
    assert r5["pool_size"] == 5 and r5["top4"] == 0.0 and r5["top5"] == 1.0


def test_r_precision_pools_use_distinct_texts_and_shrink():
    # 5 distinct texts repeated 20 times; every motion sits exactly on its text: top1 = 1 (a pool with repeats
    # of the true text would tie it with itself)
    rng = np.random.default_rng(3)
    ids = np.tile(np.arange(5), 20)
    text = rng.normal(size=(5, 6))[ids]
    r = r_precision(text, text, ids, rng=np.random.default_rng(0))
    assert r["pool_size"] == 5 and r["top1"] == 1.0
    # random motions against 5 texts: chance is k / 5
    motion = rng.normal(size=(100, 6))
    rr = repeated(lambda g: r_precision(motion, text, ids, rng=g), repeats=10, seed=1)
    assert rr["pool_size"] == {"mean": 5.0, "conf95": 0.0}
    # the first row of each id is that text's embedding: later rows' text embeddings are ignored
    noisy = text.copy()
    noisy[5:] += 100.0
    assert r_precision(text, noisy, ids, rng=np.random.default_rng(0))["top1"] == 1.0
    assert r_precision(text, np.roll(text, 1, axis=0), ids, rng=np.random.default_rng(0))["top1"] < 1.0
    with pytest.raises(ValueError, match="needs >= 2"):
        r_precision(text, text, np.zeros(100))
    with pytest.raises(ValueError, match="needs >= 2"):
        r_precision(text, text, ids, pool_size=1)


def test_r_precision_bound_by_hand_and_above_every_class_level_evaluator():
    ids = np.arange(200) % 100  # 100 distinct texts, each twice
    g = np.random.default_rng(0)
    # a motion that tells its text: 1; one class of equally frequent texts: k / P exactly (every pool a P-way tie)
    assert gm.r_precision_bound(ids, list(ids), rng=g)["top1"] == 1.0
    one = gm.r_precision_bound(ids, [0] * 200, rng=g)
    assert one["pool_size"] == 32 and one["top1"] == pytest.approx(1 / 32) and one["top3"] == pytest.approx(3 / 32)
    # frequencies decide within a class: texts 0 (3 rows) and 1 (1 row) of one class, pools of both: the Bayes
    # ranking puts text 0 first, right for 3 of the 4 motions at top-1 and for all at top-2
    two = gm.r_precision_bound([0, 0, 0, 1], ["c"] * 4, top_k=2, rng=g)
    assert two == {"top1": 0.75, "top2": 1.0, "pool_size": 2}
    # counts given from elsewhere replace the rows' own; a class unseen with the true text scores it 0 (last place)
    assert gm.r_precision_bound([0, 1], ["c", "c"], counts={("c", 1): 5}, rng=g)["top1"] == 0.5
    # 10 classes of 10 equally frequent texts. An evaluator that knows the class and nothing else (motions at their
    # class's centre, each text a little off it, in no order) ranks a class's texts at random: it reaches the bound
    cls = (ids // 10).tolist()
    centre = g.normal(size=(10, 8))
    text = centre[cls] + 0.01 * g.normal(size=(100, 8))[ids]
    rp = repeated(lambda r: r_precision(centre[cls], text, ids, rng=r), 20)
    bound = repeated(lambda r: gm.r_precision_bound(ids, cls, rng=r), 20)
    assert rp["top1"]["mean"] == pytest.approx(bound["top1"]["mean"], abs=0.03)
    assert rp["top3"]["mean"] == pytest.approx(bound["top3"]["mean"], abs=0.03)
    # each pool holds X ~ hypergeometric(99 texts, 9 of the class, 31 drawn) other texts of the motion's class,
    # all as frequent as the true one: the bound is E[1 / (1 + X)] = 0.3073
    x = np.arange(10)
    assert bound["top1"]["mean"] == pytest.approx((scipy.stats.hypergeom(99, 9, 31).pmf(x) / (1 + x)).sum(), abs=0.01)
    with pytest.raises(ValueError, match="3 text ids but 2 classes"):
        gm.r_precision_bound([0, 1, 2], [0, 1])


def test_matching_score_by_hand():
    m = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    t = np.array([[3.0, 4.0], [1.0, 1.0], [2.0, 1.0]])  # distances 5, 0, 1
    assert matching_score(m, t) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="shapes differ"):
        matching_score(m, t[:2])


def test_repeated_statistics():
    values = iter([1.0, 3.0, 1.0, 3.0])
    r = repeated(lambda rng: next(values), repeats=4)
    assert r == {"value": {"mean": 2.0, "conf95": pytest.approx(1.96 * 1.0 / 2.0)}}
    seen = []
    repeated(lambda rng: seen.append(rng.integers(1 << 30)) or 0.0, repeats=3, seed=9)
    assert seen == [int(np.random.default_rng([9, r]).integers(1 << 30)) for r in range(3)]


# ----------------------------------------------------------------------------------------------- PFC


def accelerating(frames, accel, v0=0.0):
    """Horizontal x offsets [frames, 3] of a path starting at v0 m/s with constant acceleration (m/s^2)."""
    t = np.arange(frames) / FPS
    path = np.zeros((frames, 3))
    path[:, 0] = v0 * t + 0.5 * accel * t**2
    return path


def test_pfc_still_and_constant_velocity_are_zero():
    assert pfc(standing(30)) == 0.0
    t = np.arange(30) / FPS
    walk = translated(np.stack([0.8 * t, 0 * t, 0.3 * t], axis=-1))  # feet slide, but the root never accelerates
    assert pfc(walk) == 0.0
    # the vertical acceleration is clamped at 0: a drop (negative y acceleration) while sliding does not count
    drop = translated(np.stack([0.8 * t, -0.5 * 9.81 * t**2, 0 * t], axis=-1))
    assert pfc(drop) == 0.0
    lift = translated(np.stack([0.8 * t, 0.5 * 9.81 * t**2, 0 * t], axis=-1))
    assert pfc(lift) > 0.0


def test_pfc_skating_by_hand():
    frames = 20
    for a in (1.0, 2.0):
        body = translated(accelerating(frames, a))
        # |a_t| is constant, so A_t = 1; each foot moves 0.5 a (2k + 3) / fps^2 metres in frame k + 1 -> k + 2
        k = np.arange(frames - 2)
        step = 0.5 * a * (2 * k + 3) / FPS**2
        assert pfc(body) == pytest.approx(float((step * step).mean()), rel=1e-9)
    assert pfc(translated(accelerating(frames, 2.0))) == pytest.approx(4 * pfc(translated(accelerating(frames, 1.0))))


def test_pfc_foot_pairing_and_velocity_units():
    # pelvis accelerating at a constant rate; the four foot joints slide at different constant speeds (m / frame)
    frames = 12
    body = translated(accelerating(frames, 1.0))
    speeds = {"left_ankle": 0.01, "left_foot": 0.02, "right_ankle": 0.03, "right_foot": 0.04}
    for name, s in speeds.items():
        body[:, JOINT[name], 0] = 0.0  # the feet do not follow the root along x
        body[:, JOINT[name], 2] = s * np.arange(frames)  # along z, per frame
    # min(left ankle, left foot) * min(right ankle, right foot) = 0.01 * 0.03, whatever the fps (per frame)
    assert pfc(body) == pytest.approx(0.01 * 0.03, rel=1e-9)
    assert pfc(body, fps=30) == pytest.approx(0.01 * 0.03, rel=1e-9)
    # one planted joint on each side stops the score
    body[:, JOINT["left_foot"], 2] = 0.0
    assert pfc(body) == pytest.approx(0.0, abs=1e-15)


def test_pfc_normalised_acceleration():
    # the root accelerates (1 m/s^2) only in the first half, then moves at constant velocity: A_t = 1 then 0
    frames = 12
    x = np.zeros(frames)
    v, dt = 0.0, 1 / FPS
    for i in range(1, frames):
        a = 1.0 if i <= 5 else 0.0
        v += a * dt
        x[i] = x[i - 1] + v * dt
    body = translated(np.stack([x, 0 * x, 0 * x], axis=-1))
    for j in FOOT_JOINTS:
        body[:, j, 2] = 0.02 * np.arange(frames)  # feet slide 2 cm per frame along z, not along x
        body[:, j, 0] = 0.0
    # root_a_t = (x_{t+2} - 2 x_{t+1} + x_t) / dt^2 = 1 for t + 1 <= 4, i.e. t = 0..3 (4 of the 10 frames)
    assert pfc(body) == pytest.approx(0.02 * 0.02 * 4 / 10, rel=1e-6)


def test_pfc_batch_and_score_scale():
    frames = 20
    skate, still = translated(accelerating(frames, 1.0)), standing(frames)
    batch = np.stack([skate, still])
    np.testing.assert_allclose(pfc(batch), [pfc(skate), 0.0])
    assert pfc_score(batch) == pytest.approx(10_000 * pfc(skate) / 2)
    assert pfc_score(batch, mask=[True, False]) == pytest.approx(10_000 * pfc(skate))
    assert pfc_score([skate, still[:7]]) == pytest.approx(10_000 * pfc(skate) / 2)  # varying lengths
    with pytest.raises(ValueError, match=">= 3 frames"):
        pfc(still[:2])


# ----------------------------------------------------------------------------------------------- skating


def test_foot_skating_cm_per_second():
    assert foot_skating(standing()) == pytest.approx(0.0, abs=1e-9)
    t = np.arange(T) / FPS
    slide = translated(np.stack([0.3 * t, 0 * t, 0.4 * t], axis=-1))  # 0.5 m/s on the floor
    assert foot_skating(slide) == pytest.approx(50.0)
    assert foot_skating(slide, fps=10) == pytest.approx(25.0)
    lifted = slide + [0.0, 0.20, 0.0]  # 20 cm above the floor: never in contact
    assert foot_skating(lifted) == 0.0
    # half on the floor and still, half lifted and sliding: only the planted half counts
    half = np.concatenate([standing(5), lifted[5:]])
    assert foot_skating(half) == pytest.approx(0.0, abs=1e-9)
    # half sliding on the floor, half sliding lifted: only the 4 floor pairs count, at 50 cm/s
    mixed = np.concatenate([slide[:5], lifted[5:]])
    assert foot_skating(mixed) == pytest.approx(50.0)


def test_foot_skating_per_joint_surface_and_mask():
    t = np.arange(T) / FPS
    slide = translated(np.stack([0.5 * t, 0 * t, 0 * t], axis=-1))
    # only the right foot is in contact: the others 20 cm up, the right ankle and ball sliding at 1 m/s
    one = standing()
    for j in FOOT_JOINTS:
        one[:, j, 1] += 0.2
    for name in ("right_ankle", "right_foot"):
        one[:, JOINT[name], 1] -= 0.2
        one[:, JOINT[name], 0] += 1.0 * t
    assert foot_skating(one) == pytest.approx(100.0)
    # on a 0.4 m platform: in contact with it, not with the floor
    up = slide + [0.0, 0.4, 0.0]
    plat = lambda xz: np.full(xz.shape[:-1], 0.4)  # noqa: E731
    assert foot_skating(up, surface=plat) == pytest.approx(50.0)
    assert foot_skating(up) == 0.0
    both = np.stack([slide, standing()])
    assert foot_skating(both) == pytest.approx(25.0)
    assert foot_skating(both, mask=[True, False]) == pytest.approx(50.0)
    assert foot_skating(both, surface=[None, plat], scene=[0, 1]) == pytest.approx(50.0)


# ----------------------------------------------------------------------------------------------- scene / goal


def test_footprint_distance_and_goal_accuracy():
    lo, hi = np.array([0.0, 0.0]), np.array([2.0, 1.0])
    assert footprint_distance([1.0, 0.5], lo, hi) == 0.0  # inside
    assert footprint_distance([2.0, 1.0], lo, hi) == 0.0  # on the corner
    assert footprint_distance([3.0, 0.5], lo, hi) == pytest.approx(1.0)  # beside, +x
    assert footprint_distance([1.0, -0.25], lo, hi) == pytest.approx(0.25)  # beside, -z
    assert footprint_distance([-0.3, 1.4], lo, hi) == pytest.approx(np.hypot(0.3, 0.4))  # diagonal from a corner
    pts = np.array([[1.0, 0.5], [3.0, 0.5], [-0.5, 0.5], [5.0, 5.0]])
    d = footprint_distance(pts, lo, hi)
    np.testing.assert_allclose(d, [0.0, 1.0, 0.5, np.hypot(3.0, 4.0)])
    assert goal_accuracy(d) == pytest.approx(2 / 4)  # 0.5 itself counts
    assert goal_accuracy(d, radius=0.4) == pytest.approx(1 / 4)
    assert goal_accuracy(d, radius=1.0) == pytest.approx(3 / 4)
    with pytest.raises(ValueError, match="no distances"):
        goal_accuracy([])


def test_scene_violations():
    floor_min, floor_max = np.array([0.0, 0.0]), np.array([4.0, 4.0])
    boxes_min = np.array([[1.0, 1.0], [3.0, 3.0]])
    boxes_max = np.array([[2.0, 2.0], [3.5, 3.5]])
    path = np.array(
        [
            [0.5, 0.5],  # ok
            [-0.2, 0.5],  # off the floor
            [-0.5, 0.5],  # off the floor
            [0.5, 4.1],  # off the floor
            [1.5, 1.5],  # inside box 0
            [1.9, 1.2],  # inside box 0
            [2.0, 1.5],  # on box 0's edge: not strictly inside
            [4.0, 4.0],  # on the floor's corner: on the floor
            [2.5, 2.5],  # between the boxes
            [0.5, 3.0],  # ok
        ]
    )
    frames = scene_violation_frames(path, floor_min, floor_max, boxes_min, boxes_max)
    np.testing.assert_array_equal(frames, [0, 1, 1, 1, 1, 1, 0, 0, 0, 0])
    assert scene_violations(path, floor_min, floor_max, boxes_min, boxes_max) == pytest.approx(0.5)
    assert scene_violations(path, floor_min, floor_max, boxes_min, boxes_max, exempt=[True, False]) == pytest.approx(
        0.3
    )
    assert scene_violations(path, floor_min, floor_max, boxes_min, boxes_max, exempt=[False, True]) == pytest.approx(
        0.5
    )
    # no boxes at all; a batch with a mask
    assert scene_violations(path, floor_min, floor_max, np.zeros((0, 2)), np.zeros((0, 2))) == pytest.approx(0.3)
    batch = np.stack([path, np.full_like(path, 0.5)])
    assert scene_violation_frames(batch, floor_min, floor_max, boxes_min, boxes_max).shape == (2, 10)
    assert scene_violations(batch, floor_min, floor_max, boxes_min, boxes_max) == pytest.approx(0.25)
    assert scene_violations(batch, floor_min, floor_max, boxes_min, boxes_max, mask=[False, True]) == 0.0
    with pytest.raises(ValueError, match="exempt has 1 entries"):
        scene_violations(path, floor_min, floor_max, boxes_min, boxes_max, exempt=[True])


def test_candidate_scores_count_violations_and_the_miss_beyond_the_slack():
    from scemos_jax.generation import GOAL_SLACK_M, VIOLATION_WEIGHT_M, candidate_scores

    t = np.linspace(0.0, 1.0, 11)[:, None]
    floor = ((0.0, 0.0), (4.0, 4.0))
    box = (np.array([[2.0, 2.0]]), np.array([[3.0, 3.0]]))  # a table in the middle of the room
    inside = np.concatenate([np.full((11, 1), 1.0), 1.0 + 2.0 * t], axis=1)  # (1, 1) -> (1, 3): on the floor
    out = np.concatenate([np.full((11, 1), 3.5), 3.0 + t], axis=1)  # (3.5, 3) -> (3.5, 4): ends on the wall
    leave = np.concatenate([np.full((11, 1), 3.5), 3.0 + 2.0 * t], axis=1)  # 5 of 11 frames past the wall
    cross = np.concatenate([0.5 + 3.0 * t, np.full((11, 1), 2.5)], axis=1)  # through the table
    s = candidate_scores(np.stack([inside, out, leave, cross]), *floor, *box)
    through = np.mean((cross[:, 0] > 2.0) & (cross[:, 0] < 3.0))
    np.testing.assert_allclose(s, [0.0, 0.0, VIOLATION_WEIGHT_M * 5 / 11, VIOLATION_WEIGHT_M * through])
    # the target is exempt (a goal on or beside it), and so is what a seated start sits on
    np.testing.assert_allclose(candidate_scores(cross[None], *floor, *box, goal_xz=(3.4, 2.5))[0],
                               max(np.linalg.norm(cross[-1] - (3.4, 2.5)) - GOAL_SLACK_M, 0.0))  # fmt: skip
    np.testing.assert_allclose(candidate_scores(cross[None], *floor, *box, start_xz=(2.5, 2.5)), [0.0])
    # the goal term: 0 within the slack, the excess beyond it
    g = candidate_scores(np.stack([inside, inside]), *floor, *box, goal_xz=(1.0, 3.0 + GOAL_SLACK_M + 0.7))
    np.testing.assert_allclose(g, [0.7, 0.7])
    assert candidate_scores(inside[None], *floor, np.zeros((0, 2)), np.zeros((0, 2)), goal_xz=(1.2, 3.0))[0] == 0.0
    # a goal between two tables exempts only the one it is nearer: the path through the other still violates
    two = (np.array([[2.0, 2.0], [2.0, 3.2]]), np.array([[3.0, 3.0], [3.0, 4.0]]))
    near_second = (3.4, 3.15)  # 0.40 m from the first table, 0.40 m from the second, nearer the second's centre
    low = np.concatenate([0.5 + 3.0 * t, np.full((11, 1), 2.5)], axis=1)  # crosses the first, ends at (3.5, 2.5)
    high = np.concatenate([0.5 + 3.0 * t, np.full((11, 1), 3.6)], axis=1)  # crosses the second, ends at (3.5, 3.6)
    s = candidate_scores(np.stack([low, high]), *floor, *two, goal_xz=near_second)
    # the miss is measured from the second table's footprint: (3.5, 2.5) is 0.86 m from it, (3.5, 3.6) 0.5 m
    miss = np.maximum(np.hypot([0.5, 0.5], [0.7, 0.0]) - GOAL_SLACK_M, 0.0)
    np.testing.assert_allclose(s, [VIOLATION_WEIGHT_M * through, 0.0] + miss)
    inner = (2.5, 2.9)  # in the first table: it is exempt, the crossing costs nothing, and (3.5, 2.5) is beside it
    np.testing.assert_allclose(candidate_scores(low[None], *floor, *two, goal_xz=inner), [0.0])
    # a long bed whose far end the goal point is on: stopping at its near end reaches it (measured from the point
    # it would miss by 1.9 m); a goal with no box within the slack is still measured from the point
    bed = (np.array([[1.0, 1.0]]), np.array([[1.8, 3.2]]))
    near_end = np.concatenate([np.full((11, 1), 1.4), 0.2 + 0.4 * t], axis=1)  # ends at (1.4, 0.6), 0.4 m short
    np.testing.assert_allclose(candidate_scores(near_end[None], *floor, *bed, goal_xz=(1.4, 3.0)), [0.0])
    np.testing.assert_allclose(candidate_scores(near_end[None], *floor, *bed, goal_xz=(3.4, 0.6)),
                               [max(2.0 - GOAL_SLACK_M, 0.0)])  # fmt: skip
    # only a box the prompt names can be the goal's: a goal on the table for "take a walk" exempts nothing, so
    # the crossing violates and the miss is measured from the point; with two tables, the named one is exempt
    goal_on_table = (3.4, 2.5)
    walk = candidate_scores(cross[None], *floor, *box, goal_xz=goal_on_table, goal_boxes=[False])[0]
    np.testing.assert_allclose(walk, VIOLATION_WEIGHT_M * through + max(0.1 - GOAL_SLACK_M, 0.0))
    s = candidate_scores(np.stack([low, high]), *floor, *two, goal_xz=near_second, goal_boxes=[True, False])
    to_first = np.hypot([0.5, 0.5], [0.0, 0.6])  # (3.5, 2.5) and (3.5, 3.6) from the first table's footprint
    np.testing.assert_allclose(s, [0.0, VIOLATION_WEIGHT_M * through] + np.maximum(to_first - GOAL_SLACK_M, 0.0))


def test_the_cli_mirrors_generation_defaults():
    """The CLI keeps copies of generation's choices so that `--help` does not import JAX; they must agree."""
    from scemos_jax import cli, generation

    assert cli.SELECTIONS == generation.SELECTIONS and cli.DEFAULT_REFINE == generation.DEFAULT_REFINE
    assert cli.GOAL_READOUTS == generation.GOAL_READOUTS and cli.GOAL_VIEWS == generation.GOAL_VIEWS
