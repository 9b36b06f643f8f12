"""The trajectory refiner: receptive field, ROOT replacement, the eq. 5 loss values, and a tiny training run
that removes foot sliding from a perturbed root trajectory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import floor_scene

from scemos_jax import motion as M
from scemos_jax import rotations as R
from scemos_jax.data.format import DatasetWriter
from scemos_jax.data.windows import WindowLoader
from scemos_jax.models.refiner import (
    LOCAL_DIM,
    RefinerConfig,
    TrajectoryRefiner,
    root_positions,
    trajectory_loss,
)
from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_JOINTS, JOINT, NUM_JOINTS, forward_kinematics
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.refiner_stage import RefinerStage, refiner_context

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)


def planted_walk(num_frames, *, freq=0.9, amp=0.35, turn=0.0, heading=0.0, start=(0.0, 0.0), seed=0):
    """A walk whose stance ankle is planted: the root moves exactly opposite to the stance ankle's motion
    relative to the body, and its height keeps that ankle at its rest height above the floor.

    The legs swing sinusoidally (hip angle amplitude ``amp`` rad, ``freq`` steps per second per leg); the swinging
    leg flexes its knee (with the hip compensating) so its foot clears the floor; the body turns at ``turn``
    rad/s. Returns world positions [T, J, 3] and local quaternions [T, J, 4]."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / M.FPS
    phase = 2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi)
    swing_left = np.cos(phase) > 0  # the left hip angle decreases (foot moves forward) while cos > 0
    kl = 0.9 * np.maximum(0, np.cos(phase)) ** 2
    kr = 0.9 * np.maximum(0, -np.cos(phase)) ** 2
    aa = np.zeros((num_frames, NUM_JOINTS, 3))
    aa[:, 0, 1] = heading + turn * t
    aa[:, JOINT["left_hip"], 0] = -amp * np.sin(phase) - 0.5 * kl
    aa[:, JOINT["right_hip"], 0] = amp * np.sin(phase) - 0.5 * kr
    aa[:, JOINT["left_knee"], 0] = kl
    aa[:, JOINT["right_knee"], 0] = kr
    aa[:, JOINT["left_shoulder"], 2] = -1.2
    aa[:, JOINT["right_shoulder"], 2] = 1.2
    q = R.axis_angle_to_quat(aa)
    rel, _ = forward_kinematics(R.quat_to_matrix(q), np.zeros((num_frames, 3)))  # body-relative, world-oriented
    ankles = rel[:, [JOINT["left_ankle"], JOINT["right_ankle"]]]  # [T, 2, 3]
    stance = swing_left.astype(int)  # index 1 (right) stands while the left swings
    idx = np.arange(num_frames)
    now, before = ankles[idx, stance], ankles[np.maximum(idx - 1, 0), stance]
    step = -(now - before)
    step[0] = 0.0
    root = np.stack(
        [start[0] + np.cumsum(step[:, 0]), ANKLE_HEIGHT - now[:, 1], start[1] + np.cumsum(step[:, 2])], axis=-1
    )
    return (rel + root[:, None]).astype(np.float32), q.astype(np.float32)


def write_planted_dataset(path, per_scene=(6, 1, 3), frames=200, seed=0):
    w = DatasetWriter(path, name="planted walks", source="test", overwrite=True)
    rng = np.random.default_rng(seed)
    for split, n in zip(("train", "val", "test"), per_scene):
        meta, mesh = floor_scene(f"floor_{split}")
        w.add_scene(meta, mesh, split)
        for k in range(n):
            pos, q = planted_walk(
                frames, freq=rng.uniform(0.7, 1.1), amp=rng.uniform(0.25, 0.45), turn=rng.uniform(-0.4, 0.4),
                heading=rng.uniform(-np.pi, np.pi), start=rng.uniform(-1, 1, 2), seed=int(rng.integers(1 << 30)),
            )  # fmt: skip
            w.add_sequence(f"{split}_{k}", scene=meta.id, split=split, positions=pos, rotations=q,
                           contacts=M.foot_contacts(pos), texts=[(0, frames, "walk")])  # fmt: skip
    return w.finish()


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_planted_dataset(tmp_path_factory.mktemp("planted") / "walks")


def foot_sliding(raw, contacts):
    """Mean horizontal speed (m/s) of the 4 foot joints over the frames where they are in contact.

    raw: [B, T, 268] unnormalised features; contacts: [B, T, 4] in {0, 1}."""
    feet = np.asarray(M.decode_positions(raw))[..., list(FOOT_JOINTS), :]  # [B, T, 4, 3]
    speed = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=1), axis=-1) * M.FPS  # [B, T-1, 4]
    c = contacts[:, 1:]
    return float((speed * c).sum() / c.sum())


def test_planted_walk_generator(ds):
    pos, _ = planted_walk(120, turn=0.3, seed=3)
    contacts = M.foot_contacts(pos)
    ankles = pos[:, [FOOT_JOINTS[0], FOOT_JOINTS[1]]]
    speed = np.linalg.norm(np.diff(ankles[..., [0, 2]], axis=0), axis=-1) * M.FPS
    assert (speed * contacts[1:, :2]).max() < 1e-4  # planted ankles do not slide
    assert 0.3 < contacts[:, :2].mean() < 0.7 and np.abs(pos[:, 0, 1] - 0.93).max() < 0.1
    travel = np.linalg.norm(pos[-1, 0, [0, 2]] - pos[0, 0, [0, 2]])
    assert 3.0 < travel < 8.0  # about 0.5-1.3 m/s for 6 s
    assert len(WindowLoader(ds, "train", 8).windows) == 6 * 7


def test_receptive_field_is_exact():
    cfg = RefinerConfig(channels=16, num_blocks=1, kernel_size=5)
    assert cfg.receptive_field == 13
    model = TrajectoryRefiner(cfg)
    x = jax.random.normal(jax.random.PRNGKey(0), (1, 40, LOCAL_DIM))
    params = model.init(jax.random.PRNGKey(1), x)["params"]
    out0 = model.apply({"params": params}, x)
    np.testing.assert_array_equal(np.asarray(out0), 0.0)  # zero-initialised head: a fresh model predicts the mean
    params["conv_out"]["Conv_0"]["kernel"] = jax.random.normal(jax.random.PRNGKey(2), (1, 16, 3))
    f = jax.jit(lambda p, x: model.apply({"params": p}, x))
    base = np.asarray(f(params, x))
    half = cfg.receptive_field // 2
    for s in (0, 20, 39):
        diff = np.abs(np.asarray(f(params, x.at[:, s].add(1.0))) - base).max(-1)[0]  # [T]
        near = np.abs(np.arange(40) - s) <= half
        assert (diff[~near] == 0).all() and (diff[near] > 1e-6).all()


def test_refine_replaces_the_root_only(ds):
    cfg = RefinerConfig(channels=16, num_blocks=1)
    model = TrajectoryRefiner(cfg)
    feats = jnp.asarray(next(WindowLoader(ds, "train", 2))["features"])
    params = model.init(jax.random.PRNGKey(0), feats[..., M.LOCAL])["params"]
    params["conv_out"]["Conv_0"]["bias"] = jnp.asarray([0.5, -1.0, 2.0])
    out = model.apply({"params": params}, feats, method=TrajectoryRefiner.refine)
    np.testing.assert_array_equal(np.asarray(out[..., 3:]), np.asarray(feats[..., 3:]))
    pred = model.apply({"params": params}, feats[..., M.LOCAL])
    np.testing.assert_array_equal(np.asarray(out[..., M.ROOT]), np.asarray(pred))
    assert np.abs(np.asarray(out[..., M.ROOT] - feats[..., M.ROOT])).max() > 0.1


def test_root_positions_match_decode_root_and_loss_values(ds):
    loader = WindowLoader(ds, "train", 4, shuffle=False)
    feats = next(loader)["features"]
    raw = ds.normalizer.denormalize(feats)
    np.testing.assert_allclose(np.asarray(root_positions(jnp.asarray(raw[..., M.ROOT]))),
                               M.decode_root(raw)[0], atol=1e-5)  # fmt: skip
    cfg = RefinerConfig()
    ctx = refiner_context(ds.normalizer)
    target = jnp.asarray(feats[..., M.ROOT])
    loss, parts = trajectory_loss(cfg, target, target, ctx["norm_mean"], ctx["norm_std"])
    assert float(loss) == 0.0
    # a constant dx error of eps metres per frame: x drifts by t * eps at frame t (frame 0's displacement is not
    # integrated) and the x velocity is off by eps * fps everywhere; means over T frames and 3 axes
    eps, t = 0.01, feats.shape[1]
    pred = target.at[..., 0].add(eps / ctx["norm_std"][0])
    loss, parts = trajectory_loss(cfg, pred, target, ctx["norm_mean"], ctx["norm_std"])
    np.testing.assert_allclose(float(parts["pos_l1"]), eps * (t - 1) / 2 / 3, rtol=1e-3)
    np.testing.assert_allclose(float(parts["vel_l1"]), eps * M.FPS / 3, rtol=1e-3)
    np.testing.assert_allclose(float(loss), float(parts["pos_l1"] + parts["vel_l1"]), rtol=1e-6)
    # padding rows (weight 0) do not count, whatever they hold
    bad = pred.at[0].add(5.0)
    w = jnp.asarray([0.0, 1.0, 1.0, 1.0])
    l_pad, _ = trajectory_loss(cfg, bad, target, ctx["norm_mean"], ctx["norm_std"], w)
    l_ref, _ = trajectory_loss(cfg, pred[1:], target[1:], ctx["norm_mean"], ctx["norm_std"])
    np.testing.assert_allclose(float(l_pad), float(l_ref), rtol=1e-5)


def test_refiner_removes_foot_sliding(ds):
    """Train a tiny refiner on planted walks, then corrupt the root of unseen test walks with a lateral drift
    and per-frame noise; refining must bring foot sliding and root error back down."""
    stage = RefinerStage(
        RefinerConfig(channels=32, num_blocks=1, kernel_size=5),
        OptimConfig.cosine(lr=3e-3, warmup_steps=20, total_steps=300, weight_decay=0.0),
    )
    loader = WindowLoader(ds, "train", 16, seed=0)
    ctx = refiner_context(ds.normalizer)
    key = jax.random.PRNGKey(0)
    state = stage.init_state(key, next(loader), ctx)
    step = jax.jit(stage.train_step)
    losses = []
    for _ in range(300):
        state, metrics = step(state, next(loader), key, ctx)
        losses.append(float(metrics["loss"]))
    assert np.mean(losses[-20:]) < 0.3 * np.mean(losses[:5])

    test = next(WindowLoader(ds, "test", 21, shuffle=False, repeat=False, drop_remainder=False))
    assert test["mask"].all()
    norm = ds.normalizer
    gt = norm.denormalize(test["features"])  # [B, T, 268] raw
    rng = np.random.default_rng(0)
    bad = gt.copy()
    bad[..., 0] += 0.012 + rng.normal(0, 0.01, bad.shape[:2])  # 0.24 m/s lateral drift plus jitter
    bad[..., 2] += rng.normal(0, 0.01, bad.shape[:2])
    bad[..., 1] += rng.normal(0, 0.02, bad.shape[:2])
    refined_norm = np.asarray(stage.refine(state.params, norm.normalize(bad)))
    refined = norm.denormalize(refined_norm)
    # the prediction reads only the local features: the corrupted root does not leak into it
    clean_norm = np.asarray(stage.refine(state.params, test["features"]))
    np.testing.assert_allclose(refined_norm, clean_norm, atol=1e-6)

    contacts = (gt[..., M.CONTACT] > 0.5).astype(np.float32)
    slide = {k: foot_sliding(v, contacts) for k, v in (("gt", gt), ("bad", bad), ("refined", refined))}
    root = lambda x: np.asarray(M.decode_root(x)[0])  # noqa: E731
    err_bad = np.abs(root(bad) - root(gt)).mean()
    err_refined = np.abs(root(refined) - root(gt)).mean()
    assert slide["gt"] < 0.06 and slide["bad"] > 0.25
    assert slide["refined"] < 0.5 * slide["bad"] and slide["refined"] < slide["gt"] + 0.1, slide
    assert err_refined < 0.5 * err_bad, (err_refined, err_bad)
