"""Metrics of generated motion (NumPy): the HumanML3D evaluator metrics and physical / scene plausibility.

Embedding metrics follow the text-to-motion protocol of HumanML3D (Guo et al. 2022, ``utils/metrics.py`` of
their code); their inputs are evaluator embeddings, float arrays [N, D]:

* :func:`frechet_distance` — FID between Gaussian fits of two embedding sets.
* :func:`diversity` — mean distance between randomly paired motion embeddings.
* :func:`r_precision` — top-1/2/3 retrieval accuracy of a motion's text from a pool of texts.
* :func:`r_precision_bound` — the highest expected R-precision of an evaluator that sees only what a motion
  reveals of its text (a class), under :func:`r_precision`'s protocol.
* :func:`matching_score` — MM-Dist, the mean motion-to-own-text embedding distance.
* :func:`repeated` — run a sampling metric several times: mean and 95 % confidence half-width, as HumanML3D
  reports them.

Physical metrics take joint positions [T, J, 3] (world metres, y up, 20 fps) or a batch [B, T, J, 3] with an
optional ``mask`` [B] of valid windows:

* :func:`pfc` / :func:`pfc_score` — EDGE's Physical Foot Contact score (Tseng et al. 2023, ``eval/eval_pfc.py``).
* :func:`foot_skating` — horizontal speed (cm/s) of foot joints while they stay on the surface.

Scene / goal metrics on the ground plane (x, z):

* :func:`footprint_distance` — distance (m) from points to an axis-aligned box footprint.
* :func:`goal_accuracy` — fraction of goal distances within a radius.
* :func:`scene_violation_frames` / :func:`scene_violations` — frames whose pelvis leaves the walkable floor or
  enters an object's footprint.

Scene surfaces (``surface``, ``scene``) follow :mod:`scemos_jax.evaluation.metrics`: None (the floor, y = 0), a
``HeightRaster``, a function ``xz [..., 2] -> heights [...]``, or a sequence of those with ``scene`` [B].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import scipy.linalg

from scemos_jax.evaluation.metrics import (
    SOLE_OFFSET,
    Surface,
    _check_positions,
    _window_weights,
    _wmean,
    surface_heights,
)
from scemos_jax.skeleton import FOOT_JOINTS, JOINT

DEFAULT_FPS = 20.0
# EDGE prints the dataset-mean PFC multiplied by this (``out = np.mean(scores) * 10000`` in eval_pfc.py).
PFC_SCALE = 10_000.0
# Left foot = (left ankle, left foot ball), right foot = (right ankle, right foot ball); EDGE's SMPL 7, 10 / 8, 11.
PFC_LEFT = (JOINT["left_ankle"], JOINT["left_foot"])
PFC_RIGHT = (JOINT["right_ankle"], JOINT["right_foot"])
UP = 1  # y up (EDGE: z up, up_dir = 2)
FLAT = (0, 2)  # the ground-plane axes x, z


# ----------------------------------------------------------------------------------------------- embeddings


def _check_embeddings(name: str, x, min_rows: int = 1) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim != 2:
        raise ValueError(f"{name}: expected embeddings [N, D], got shape {x.shape}")
    if x.shape[0] < min_rows:
        raise ValueError(f"{name}: needs at least {min_rows} rows, got {x.shape[0]}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: embeddings contain NaN or inf")
    return x


def gaussian_stats(emb) -> tuple[np.ndarray, np.ndarray]:
    """Mean [D] and covariance [D, D] (``np.cov(rowvar=False)``, the unbiased N-1 estimate) of embeddings [N, D]."""
    x = _check_embeddings("gaussian_stats", emb, min_rows=2)
    return x.mean(axis=0), np.atleast_2d(np.cov(x, rowvar=False))


def frechet_distance_from_stats(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
    """Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2) (see :func:`frechet_distance`)."""
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    d = mu1.shape[0]
    if mu2.shape != (d,) or s1.shape != (d, d) or s2.shape != (d, d):
        raise ValueError(f"frechet_distance: mismatched statistics {mu1.shape} {s1.shape} vs {mu2.shape} {s2.shape}")
    diff = mu1 - mu2
    try:
        covmean = scipy.linalg.sqrtm(s1 @ s2)
        ok = bool(np.isfinite(covmean).all())
    except (np.linalg.LinAlgError, ValueError):
        ok = False
    if not ok:  # singular product: the usual fallback (pytorch-fid, HumanML3D) regularises both covariances
        offset = np.eye(d) * eps
        covmean = scipy.linalg.sqrtm((s1 + offset) @ (s2 + offset))
        if not np.isfinite(covmean).all():
            raise ValueError("frechet_distance: sqrtm of the covariance product is not finite even with eps * I")
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0.0, atol=1e-3):
            raise ValueError(f"frechet_distance: imaginary component {np.abs(covmean.imag).max():.3g} in sqrtm")
        covmean = covmean.real
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))


def frechet_distance(a, b, eps: float = 1e-6) -> float:
    """FID between Gaussian fits of two embedding sets a [N1, D], b [N2, D] (embedding units squared).

    ``FID = ||mu1 - mu2||^2 + Tr(S1 + S2 - 2 sqrtm(S1 S2))`` with means mu and covariances S from
    ``np.cov(rowvar=False)``; ``sqrtm`` is ``scipy.linalg.sqrtm``. When the matrix square root is not finite
    (a singular product), it is recomputed from ``(S1 + eps I)(S2 + eps I)``; a complex result whose diagonal
    has an imaginary part within 1e-3 of 0 keeps its real part, a larger one raises ValueError. Needs >= 2 rows
    in each set and the same D.
    """
    a = _check_embeddings("frechet_distance", a, min_rows=2)
    b = _check_embeddings("frechet_distance", b, min_rows=2)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"frechet_distance: embedding sizes differ, {a.shape[1]} vs {b.shape[1]}")
    return frechet_distance_from_stats(*gaussian_stats(a), *gaussian_stats(b), eps=eps)


def diversity(emb, num_pairs: int = 300, rng: np.random.Generator | None = None) -> float:
    """HumanML3D's Diversity of embeddings [N, D] (embedding units).

    Two index sets of ``num_pairs`` indices are drawn from 0..N-1, each without replacement (independently of the
    other, so a row may be paired with itself); the result is the mean Euclidean distance
    ``mean_i ||emb[first_i] - emb[second_i]||``. HumanML3D uses 300 pairs and requires N > 300; here, when
    N < ``num_pairs``, N pairs are used (both index sets are then permutations of all rows). ``rng`` is a numpy
    Generator (default ``np.random.default_rng()``).
    """
    x = _check_embeddings("diversity", emb, min_rows=2)
    if num_pairs < 1:
        raise ValueError(f"diversity: num_pairs must be >= 1, got {num_pairs}")
    rng = np.random.default_rng() if rng is None else rng
    n = x.shape[0]
    k = min(num_pairs, n)
    first = rng.choice(n, k, replace=False)
    second = rng.choice(n, k, replace=False)
    return float(np.linalg.norm(x[first] - x[second], axis=-1).mean())


def r_precision(
    motion_emb,
    text_emb,
    text_ids,
    *,
    pool_size: int = 32,
    top_k: int = 3,
    rng: np.random.Generator | None = None,
) -> dict[str, float]:
    """R-precision: how often a motion's own text is among the k texts nearest to it, k = 1..top_k.

    motion_emb [N, D] and text_emb [N, D] are row-paired (row i = motion i and the embedding of its text);
    ``text_ids`` [N] identifies each row's text (equal ids = the same text). Each distinct text is represented
    by the text embedding of the first row with its id. For every motion i, a pool is made of its own text and
    ``P - 1`` other *distinct* texts, sampled without replacement from the distinct ids present that differ
    from ``text_ids[i]``, with ``P = min(pool_size, number of distinct texts)``. The Euclidean distances from
    motion i to the pool's text embeddings rank the pool; the true text's rank is the number of other pool
    texts at a distance <= its own (ties are broken against the true text, so an evaluator that maps every
    input to the same point scores 0), and ``top{k}`` is the fraction of motions whose true text has rank < k.

    HumanML3D instead shuffles the test set into batches of 32 and ranks each motion against the 32 texts of its
    batch. Pools here use distinct texts because the synthetic data's templated texts repeat: a duplicate of the
    true text in the pool would be an exact tie that no evaluator can resolve (and a ranking rule would decide
    the score). With 32 distinct texts the chance level is k / 32, as in HumanML3D.

    Returns ``{"top1": ..., ..., "top{top_k}": ..., "pool_size": P}``. Raises ValueError when P < 2.
    """
    m = _check_embeddings("r_precision", motion_emb)
    t = _check_embeddings("r_precision", text_emb)
    ids = np.asarray(text_ids).reshape(-1)
    if t.shape != m.shape or ids.shape[0] != m.shape[0]:
        raise ValueError(
            f"r_precision: expected row-paired [N, D] embeddings and [N] ids, got {m.shape}, {t.shape}, {ids.shape}"
        )
    if top_k < 1:
        raise ValueError(f"r_precision: top_k must be >= 1, got {top_k}")
    rng = np.random.default_rng() if rng is None else rng
    _, first, own = np.unique(ids, return_index=True, return_inverse=True)
    table = t[first]  # [U, D] one embedding per distinct text
    u = table.shape[0]
    p = min(pool_size, u)
    if p < 2:
        raise ValueError(f"r_precision: pool of {p} text(s) (pool_size={pool_size}, {u} distinct texts); needs >= 2")
    own = own.reshape(-1)
    ranks = np.empty(m.shape[0], np.int64)
    for i in range(m.shape[0]):
        others = rng.choice(u - 1, p - 1, replace=False)
        others = others + (others >= own[i])  # skip the true text's index
        d_true = np.linalg.norm(m[i] - table[own[i]])
        d_others = np.linalg.norm(m[i] - table[others], axis=-1)
        ranks[i] = int((d_others <= d_true).sum())
    out = {f"top{k}": float((ranks < k).mean()) for k in range(1, top_k + 1)}
    out["pool_size"] = p
    return out


def r_precision_bound(
    text_ids,
    classes,
    *,
    counts: dict | None = None,
    pool_size: int = 32,
    top_k: int = 3,
    rng: np.random.Generator | None = None,
) -> dict[str, float]:
    """The expected R-precision of the best evaluator that knows of each motion only its class.

    Row i is a motion with text ``text_ids[i]`` and class ``classes[i]`` (any hashable: what the motion shows of
    its text, e.g. the kind of action). Pools are drawn as :func:`r_precision` draws them (the true text and
    ``P - 1`` other distinct texts of ``text_ids``). The Bayes-optimal ranking of a pool given the motion's class
    c orders its texts by ``counts[(c, text)]``, how often class c comes with that text (default: counted over
    these rows); texts of other classes score 0. Ties are in random order, so the true text tied with n others
    at the first place counts ``1 / (n + 1)`` to top-1. Classes equal to the texts give 1; one class whose texts
    are equally frequent gives ``k / P``. Returns ``{"top1": ..., "top{top_k}": ..., "pool_size": P}``."""
    ids = np.asarray(text_ids).reshape(-1)
    if len(classes) != len(ids):
        raise ValueError(f"r_precision_bound: {len(ids)} text ids but {len(classes)} classes")
    if top_k < 1:
        raise ValueError(f"r_precision_bound: top_k must be >= 1, got {top_k}")
    if counts is None:
        counts = {}
        for c, t in zip(classes, ids.tolist()):
            counts[(c, t)] = counts.get((c, t), 0) + 1
    rng = np.random.default_rng() if rng is None else rng
    table, own = np.unique(ids, return_inverse=True)
    u = len(table)
    p = min(pool_size, u)
    if p < 2:
        raise ValueError(f"r_precision_bound: pool of {p} text(s) (pool_size={pool_size}, {u} distinct texts)")
    k = np.arange(1, top_k + 1)
    total = np.zeros(top_k)
    for i, c in enumerate(classes):
        others = rng.choice(u - 1, p - 1, replace=False)
        others = others + (others >= own[i])
        mine = counts.get((c, int(table[own[i]])), 0)
        score = np.asarray([counts.get((c, int(t)), 0) for t in table[others]])
        above, tie = int((score > mine).sum()), int((score == mine).sum())
        total += np.clip((k - above) / (tie + 1), 0.0, 1.0)
    out = {f"top{j}": float(v / len(ids)) for j, v in zip(k, total)}
    out["pool_size"] = p
    return out


def matching_score(motion_emb, text_emb) -> float:
    """MM-Dist: mean Euclidean distance ``mean_i ||motion_emb[i] - text_emb[i]||`` of row-paired [N, D] embeddings."""
    m = _check_embeddings("matching_score", motion_emb)
    t = _check_embeddings("matching_score", text_emb)
    if m.shape != t.shape:
        raise ValueError(f"matching_score: shapes differ, {m.shape} vs {t.shape}")
    return float(np.linalg.norm(m - t, axis=-1).mean())


def repeated(fn: Callable[[np.random.Generator], float | dict], repeats: int = 20, seed: int = 0) -> dict:
    """Run a sampling metric ``fn(rng)`` ``repeats`` times with ``rng = np.random.default_rng([seed, r])``.

    Returns ``{key: {"mean": ..., "conf95": ...}}`` for every key of fn's dict result (a float result is keyed
    ``"value"``), with ``conf95 = 1.96 * std / sqrt(repeats)`` and the population std (ddof = 0), as HumanML3D's
    ``get_metric_statistics`` reports the 95 % confidence half-width. Example::

        repeated(lambda rng: diversity(emb, rng=rng), repeats=20)
        repeated(lambda rng: r_precision(m, t, ids, rng=rng), repeats=20)
    """
    if repeats < 1:
        raise ValueError(f"repeated: repeats must be >= 1, got {repeats}")
    runs = []
    for r in range(repeats):
        res = fn(np.random.default_rng([seed, r]))
        runs.append(dict(res) if isinstance(res, dict) else {"value": res})
    out = {}
    for key in runs[0]:
        v = np.array([float(run[key]) for run in runs])
        out[key] = {"mean": float(v.mean()), "conf95": float(1.96 * v.std() / np.sqrt(repeats))}
    return out


# ----------------------------------------------------------------------------------------------- physical


def pfc(positions, fps: float = DEFAULT_FPS, accel_tol: float = 1e-6):
    """EDGE's Physical Foot Contact score of one motion [T, J, 3] (float), or of each of a batch [B, T, J, 3] ([B]).

    EDGE's ``calc_physical_score`` (eval/eval_pfc.py), with y up instead of z and this skeleton's joints:

    * root (pelvis) velocity ``v_t = (p_{t+1} - p_t) / DT`` and acceleration ``a_t = (v_{t+1} - v_t) / DT``,
      DT = 1 / fps (EDGE: 1/30), so both *per second* (m/s, m/s^2), frames t = 0..T-3;
    * the vertical component clamped, ``a_y = max(a_y, 0)`` (falling is not penalised), then ``|a_t|`` divided
      by its maximum over the motion: ``A_t in [0, 1]``, unit-free;
    * foot speeds: the horizontal (x, z) displacement ``||f_{t+2} - f_{t+1}||`` of each foot joint, *per frame*
      (metres per frame, not divided by DT, exactly as EDGE), aligned with ``a_t``;
    * per frame ``min(left ankle, left foot) * min(right ankle, right foot) * A_t``; the score is its mean over
      the T-2 frames (units m^2 / frame^2).

    Since foot speeds are per frame, the same physical motion scores (30 / 20)^2 = 2.25 times higher at 20 fps than
    EDGE's 30 fps. EDGE divides by the maximum unguarded (NaN for a body that never accelerates); here a maximum
    acceleration <= ``accel_tol`` (m/s^2, default 1e-6: float round-off of a constant-velocity path) counts as no
    acceleration and scores 0. :func:`pfc_score` averages motions and applies EDGE's reporting scale (x 10,000).
    """
    p = _check_positions("pfc", positions)
    if p.shape[-3] < 3:
        raise ValueError(f"pfc: needs >= 3 frames, got {p.shape[-3]}")
    dt = 1.0 / fps
    root = p[..., 0, :]  # [..., T, 3]
    root_v = (root[..., 1:, :] - root[..., :-1, :]) / dt  # [..., T-1, 3]
    root_a = (root_v[..., 1:, :] - root_v[..., :-1, :]) / dt  # [..., T-2, 3]
    root_a[..., UP] = np.maximum(root_a[..., UP], 0.0)
    acc = np.linalg.norm(root_a, axis=-1)  # [..., T-2]
    scaling = acc.max(axis=-1, keepdims=True)
    still = scaling <= accel_tol
    acc = np.where(still, 0.0, acc / np.where(still, 1.0, scaling))
    feet = p[..., list(PFC_LEFT + PFC_RIGHT), :][..., list(FLAT)]  # [..., T, 4, 2]: LA, LF, RA, RF
    foot_v = np.linalg.norm(feet[..., 2:, :, :] - feet[..., 1:-1, :, :], axis=-1)  # [..., T-2, 4] per frame
    left = np.minimum(foot_v[..., 0], foot_v[..., 1])
    right = np.minimum(foot_v[..., 2], foot_v[..., 3])
    score = (left * right * acc).mean(axis=-1)
    return float(score) if score.ndim == 0 else score


def pfc_score(motions, mask=None, fps: float = DEFAULT_FPS, accel_tol: float = 1e-6) -> float:
    """EDGE's reported PFC: ``10,000 * mean over motions of pfc(motion)`` (EDGE prints ``np.mean(scores) * 10000``).

    ``motions``: a batch [B, T, J, 3] (``mask`` [B] drops padding) or a sequence of [T_i, J, 3] motions of any
    lengths. See :func:`pfc` for the per-motion score (units m^2 / frame^2 before the scale)."""
    if isinstance(motions, (list, tuple)):
        scores = np.array([pfc(m, fps, accel_tol) for m in motions], np.float64)
    else:
        p = _check_positions("pfc_score", motions)
        scores = np.atleast_1d(pfc(p if p.ndim == 4 else p[None], fps, accel_tol))
    if scores.size == 0:
        raise ValueError("pfc_score: no motions")
    return PFC_SCALE * _wmean(scores, mask)


def foot_skating(
    positions,
    surface: Surface = None,
    scene=None,
    mask=None,
    fps: float = DEFAULT_FPS,
    tol: float = 0.05,
) -> float:
    """Foot skating: mean horizontal speed (cm/s) of foot joints while they are in contact with the surface.

    For each of the 4 foot joints j (``skeleton.FOOT_JOINTS``) and frame t, the sole gap is
    ``g = y_j - SOLE_OFFSET[j] - ground(x_j, z_j)`` (``ground`` = the surface's top height, as in
    :func:`metrics.foot_contact_score`) and the joint is in contact when ``|g| <= tol`` (metres). Over every
    (joint, frame pair t, t+1) with the joint in contact at both frames, the result is the mean of
    ``100 * fps * ||xz_j(t+1) - xz_j(t)||`` (cm/s), pooled over joints, frames and valid windows (``mask`` [B]).
    It is 0.0 when no joint is ever in contact at two consecutive frames (nothing to skate; check the contact
    score alongside). positions [T, J, 3] or [B, T, J, 3] world metres.
    """
    p = _check_positions("foot_skating", positions)
    if p.shape[-3] < 2:
        raise ValueError(f"foot_skating: needs >= 2 frames, got {p.shape[-3]}")
    feet = p[..., list(FOOT_JOINTS), :]  # [..., T, 4, 3]
    ground = surface_heights(feet[..., list(FLAT)], surface, scene)  # [..., T, 4]
    contact = np.abs(feet[..., UP] - SOLE_OFFSET - ground) <= tol  # [..., T, 4]
    both = contact[..., 1:, :] & contact[..., :-1, :]  # [..., T-1, 4]
    xz = feet[..., list(FLAT)]
    speed = 100.0 * fps * np.linalg.norm(xz[..., 1:, :, :] - xz[..., :-1, :, :], axis=-1)  # [..., T-1, 4] cm/s
    w = _window_weights(mask, both.shape) * both
    total = w.sum()
    return float((w * speed).sum() / total) if total > 0 else 0.0


# ----------------------------------------------------------------------------------------------- scene / goal


def footprint_distance(xz, box_min_xz, box_max_xz):
    """Ground-plane Euclidean distance (m) from points ``xz [..., 2]`` to the axis-aligned box footprint
    ``[box_min_xz, box_max_xz]`` ([2] each, or broadcastable [..., 2]): ``||max(min - p, 0, p - max)||``, 0 on
    or inside the box. Returns a float for a single point, else an array [...]."""
    p = np.asarray(xz, np.float64)
    lo, hi = np.asarray(box_min_xz, np.float64), np.asarray(box_max_xz, np.float64)
    if p.shape[-1:] != (2,) or lo.shape[-1:] != (2,) or hi.shape[-1:] != (2,):
        raise ValueError(
            f"footprint_distance: expected [..., 2] points and boxes, got {p.shape}, {lo.shape}, {hi.shape}"
        )
    if np.any(lo > hi):
        raise ValueError("footprint_distance: box_min_xz must be <= box_max_xz")
    d = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=-1)
    return float(d) if d.ndim == 0 else d


def goal_accuracy(distances, radius: float = 0.5) -> float:
    """Fraction of goal distances (m, any shape) that are <= ``radius`` (m; default 0.5)."""
    d = np.asarray(distances, np.float64).reshape(-1)
    if d.size == 0:
        raise ValueError("goal_accuracy: no distances")
    return float((d <= radius).mean())


def scene_violation_frames(
    pelvis_xz,
    floor_min,
    floor_max,
    boxes_min,
    boxes_max,
    exempt: Sequence[bool] | np.ndarray | None = None,
) -> np.ndarray:
    """Per-frame violations (bool [T], or [B, T]) of a pelvis path ``pelvis_xz`` [T, 2] / [B, T, 2] (world x, z).

    A frame violates the scene when its pelvis is outside the walkable floor rectangle ``[floor_min, floor_max]``
    ([2] each; its boundary counts as inside) or strictly inside (``min < p < max`` on both axes) the footprint of
    any box ``[boxes_min[k], boxes_max[k]]`` ([K, 2] each) that is not ``exempt`` ([K] bool: the target object
    and objects meant to be touched, e.g. a seat the body sits on; default none exempt)."""
    p = np.asarray(pelvis_xz, np.float64)
    if p.ndim not in (2, 3) or p.shape[-1] != 2:
        raise ValueError(f"scene_violation_frames: expected pelvis_xz [T, 2] or [B, T, 2], got {p.shape}")
    fmin, fmax = np.asarray(floor_min, np.float64), np.asarray(floor_max, np.float64)
    bmin = np.asarray(boxes_min, np.float64).reshape(-1, 2)
    bmax = np.asarray(boxes_max, np.float64).reshape(-1, 2)
    if fmin.shape != (2,) or fmax.shape != (2,) or bmin.shape != bmax.shape:
        raise ValueError(
            f"scene_violation_frames: expected floor [2], [2] and boxes [K, 2], [K, 2], got {fmin.shape}, "
            f"{fmax.shape}, {bmin.shape}, {bmax.shape}"
        )
    keep = np.ones(bmin.shape[0], bool) if exempt is None else ~np.asarray(exempt, bool).reshape(-1)
    if keep.shape[0] != bmin.shape[0]:
        raise ValueError(f"scene_violation_frames: exempt has {keep.shape[0]} entries for {bmin.shape[0]} boxes")
    off_floor = np.any((p < fmin) | (p > fmax), axis=-1)  # [..., T]
    inside = np.all((p[..., None, :] > bmin[keep]) & (p[..., None, :] < bmax[keep]), axis=-1)  # [..., T, K']
    return off_floor | inside.any(axis=-1)


def scene_violations(
    pelvis_xz,
    floor_min,
    floor_max,
    boxes_min,
    boxes_max,
    exempt: Sequence[bool] | np.ndarray | None = None,
    mask=None,
) -> float:
    """Fraction of frames that violate the scene (:func:`scene_violation_frames`), over valid windows (``mask`` [B])."""
    bad = scene_violation_frames(pelvis_xz, floor_min, floor_max, boxes_min, boxes_max, exempt)
    return _wmean(bad.astype(np.float64), mask)
