"""Evaluation metrics on hand-made cases with known answers."""

import numpy as np
import pytest

from scemos_jax.evaluation.metrics import (
    BONE_RADIUS,
    body_points,
    codebook_usage,
    contact_accuracy,
    foot_contact_score,
    in_walls,
    mpjpe,
    mpjve,
    penetration,
)
from scemos_jax.scene.raster import HeightRaster
from scemos_jax.skeleton import JOINT, NUM_JOINTS, rest_positions

T = 10


def standing(frames=T, lift=0.0, x=0.0):
    """Rest pose [frames, J, 3] placed so its lowest body-model point just touches y = 0, raised by ``lift``."""
    rest = rest_positions().astype(np.float64)
    pts, radii = body_points(rest[None])
    rest[:, 1] -= (pts[0, :, 1] - radii).min()
    rest[:, 0] += x
    return np.repeat(rest[None], frames, axis=0) + np.array([0.0, lift, 0.0])


def test_mpjpe_mm_and_mask():
    gt = np.random.default_rng(0).normal(size=(2, T, NUM_JOINTS, 3))
    pred = gt.copy()
    pred[0] += [0.03, 0.04, 0.0]  # 5 cm on every joint of window 0
    assert mpjpe(pred, gt) == pytest.approx(25.0)
    assert mpjpe(pred, gt, mask=[True, False]) == pytest.approx(50.0)
    assert mpjpe(pred[0], gt[0]) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="mpjpe: expected joint positions"):
        mpjpe(pred[..., :2], gt[..., :2])
    with pytest.raises(ValueError, match="no valid windows"):
        mpjpe(pred, gt, mask=[False, False])


def test_mpjve_per_frame_and_per_second():
    gt = np.random.default_rng(1).normal(size=(3, T, NUM_JOINTS, 3))
    assert mpjve(gt + [1.0, 2.0, 3.0], gt) == pytest.approx(0.0, abs=1e-9)  # a constant offset has no velocity error
    drift = np.arange(T)[:, None, None] * np.array([0.003, 0.004, 0.0])  # 5 mm more per frame
    assert mpjve(gt + drift, gt) == pytest.approx(5.0)
    assert mpjve(gt + drift, gt, fps=20) == pytest.approx(100.0)  # mm/s at 20 fps
    # jitter on one frame: two of the T-1 differences are off by 1 cm on one joint
    jit = gt.copy()
    jit[:, 4, 3] += [0.01, 0.0, 0.0]
    assert mpjve(jit, gt) == pytest.approx(2 * 10.0 / ((T - 1) * NUM_JOINTS))


def test_foot_contact_score():
    assert foot_contact_score(standing()) == pytest.approx(1.0)
    half = standing()
    half[T // 2 :] += [0.0, 0.10, 0.0]  # lifted 10 cm: feet off the floor
    assert foot_contact_score(half) == pytest.approx(0.5)
    assert foot_contact_score(standing(lift=-0.10)) == 0.0  # 10 cm into the floor is not contact either
    # standing on a 0.4 m platform: in contact with it, not with the floor
    up = standing(lift=0.4)
    assert foot_contact_score(up, surface=lambda xz: np.full(xz.shape[:-1], 0.4)) == pytest.approx(1.0)
    assert foot_contact_score(up) == 0.0
    # one surface per window, chosen by scene index
    both = np.stack([standing(), up])
    surfaces = [None, lambda xz: np.full(xz.shape[:-1], 0.4)]
    assert foot_contact_score(both, surfaces, scene=[0, 1]) == pytest.approx(1.0)
    assert foot_contact_score(both, surfaces, scene=[1, 0]) == 0.0
    assert foot_contact_score(both, surfaces, scene=[0, 0], mask=[True, False]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs `scene`"):
        foot_contact_score(both, surfaces)


def test_contact_accuracy():
    gt = np.array([[[1, 1, 0, 0], [0, 0, 1, 1]]], np.float64)
    pred = np.array([[[0.9, 0.2, 0.1, 0.0], [0.0, 0.0, 0.6, 0.4]]])
    assert contact_accuracy(pred, gt) == pytest.approx(6 / 8)


def test_body_points_model():
    pos = standing(frames=1)
    pts, radii = body_points(pos, samples_per_bone=3)
    assert pts.shape == (1, 21 * 3, 3) and radii.shape == (63,)
    # bone 0 runs pelvis -> left hip: its points are the pelvis, the midpoint and the hip
    lh = JOINT["left_hip"]
    np.testing.assert_allclose(pts[0, 0], pos[0, 0])
    np.testing.assert_allclose(pts[0, 1], 0.5 * (pos[0, 0] + pos[0, lh]))
    np.testing.assert_allclose(pts[0, 2], pos[0, lh])
    assert radii[0] == BONE_RADIUS[lh - 1]
    assert np.all((BONE_RADIUS > 0.02) & (BONE_RADIUS < 0.12))


def test_penetration_depths():
    p = penetration(standing())
    assert p["mean_mm"] == pytest.approx(0.0, abs=1e-6) and p["max_mm"] == pytest.approx(0.0, abs=1e-6)
    low = penetration(standing(lift=-0.05))
    assert low["mean_mm"] == pytest.approx(50.0) and low["max_mm"] == pytest.approx(50.0)
    half = np.concatenate([standing(T // 2), standing(T // 2, lift=-0.05)])
    h = penetration(half)
    assert h["mean_mm"] == pytest.approx(25.0) and h["max_mm"] == pytest.approx(50.0)
    # windows: only valid ones count
    w = penetration(np.stack([standing(), standing(lift=-0.05)]), mask=[True, False])
    assert w["max_mm"] == pytest.approx(0.0, abs=1e-6)
    # a 0.2 m platform from a height raster under a body standing on the floor
    raster = HeightRaster(np.full((50, 50), 0.2, np.float32), (-1.0, -1.0), 0.04, outside=0.0)
    assert penetration(standing(), surface=raster)["max_mm"] == pytest.approx(200.0, rel=1e-5)
    # off the raster's footprint reads its `outside` height (0 here): no penetration 3 m away
    assert penetration(standing(x=3.0), surface=raster)["max_mm"] == pytest.approx(0.0, abs=1e-6)


def test_penetration_under_an_overhang():
    ceiling = lambda xz: np.full(xz.shape[:-1], 2.0)  # noqa: E731  a top surface 2 m up, the body below it
    assert penetration(standing(), surface=ceiling)["max_mm"] == pytest.approx(2000.0)  # the 2.5D rule
    # with max_depth, the deeper-than-0.3 m points are taken as free space under an overhang
    assert penetration(standing(), surface=ceiling, max_depth=0.3)["max_mm"] == 0.0


def test_penetration_reports_the_walls_apart():
    """A room 4 x 4 m with 2.5 m walls as columns of the raster: a body drifted into a wall reads ~2.5 m in the
    whole-body figures but only under `wall_*`; a body sunk 5 cm into the floor only under `scene_*`."""
    cell = 0.02
    n = 240  # 4.8 m of raster centred on the origin: the walls are the outer 0.4 m
    xs = (np.arange(n) - (n - 1) / 2) * cell
    heights = np.where((np.abs(xs)[None, :] > 2.0) | (np.abs(xs)[:, None] > 2.0), 2.5, 0.0).astype(np.float32)
    raster = HeightRaster(heights, (float(xs[0]), float(xs[0])), cell, outside=2.5)
    rect = [((-2.0, -2.0), (2.0, 2.0))]
    inside, sunk, in_wall = standing(), standing(lift=-0.05), standing(x=2.2)
    both = np.stack([inside, sunk, in_wall])  # [3, T, J, 3], one scene
    p = penetration(both, surface=[raster], scene=np.zeros(3, int), walls=rect)
    assert p["max_mm"] == pytest.approx(2500.0, rel=1e-3)  # the whole body: the wall column
    assert p["wall_max_mm"] == pytest.approx(2500.0, rel=1e-3)
    assert p["scene_max_mm"] == pytest.approx(50.0, rel=1e-3)  # the floor and furniture only: the sunk body
    assert p["scene_mean_mm"] == pytest.approx(50.0 / 3, rel=1e-3)
    assert p["wall_frames"] == pytest.approx(1 / 3)
    # per-window scene indices pick each window's rectangle; the margin widens the walls inwards
    two = [((-2.0, -2.0), (2.0, 2.0)), ((-5.0, -5.0), (5.0, 5.0))]
    xz = np.array([[[1.99, 0.0]], [[1.99, 0.0]], [[2.1, 0.0]]])
    np.testing.assert_array_equal(in_walls(xz, two, scene=[0, 1, 1]), [[True], [False], [False]])
    np.testing.assert_array_equal(in_walls(xz, two, scene=[0, 1, 1], margin=0.0), [[False], [False], [False]])
    with pytest.raises(ValueError, match="need `scene`"):
        in_walls(xz, two)


def test_codebook_usage():
    u = codebook_usage(np.array([[0, 1, 1], [2, 2, 2]]), 8)
    assert u["usage"] == pytest.approx(3 / 8)
    p = np.array([1, 2, 3]) / 6
    assert u["perplexity"] == pytest.approx(np.exp(-(p * np.log(p)).sum()))
    assert codebook_usage(np.arange(16), 16) == {"usage": 1.0, "perplexity": pytest.approx(16.0)}
    with pytest.raises(ValueError, match=r"integers in \[0, 8\)"):
        codebook_usage(np.array([0, 8]), 8)
