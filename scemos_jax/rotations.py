"""Rotation conversions, batched over any leading axes.

Every function works on NumPy arrays (host-side data pipeline) and on JAX arrays (inside jit) with the same
code: the array namespace is picked from the input. Conventions:

- quaternions are (w, x, y, z), unit norm; the sign is not canonicalised except where stated;
- rotation matrices act on column vectors: ``v_world = R @ v_local``;
- the 6D representation (Zhou et al. 2019) is the first two *columns* of R, concatenated: (R[:, 0], R[:, 1]);
- axis-angle is the rotation vector ``angle * unit_axis`` (radians), as in SMPL-X pose parameters;
- world y is up; yaw is rotation about +y, and a yaw of ``h`` turns local +Z into (sin h, 0, cos h).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-8


def xp_of(*arrays):
    """The array namespace of the inputs: jax.numpy if any is a JAX array or tracer, else NumPy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def trailing(values, like):
    """A constant vector shaped to broadcast against ``like`` along its last axis, with equal rank (explicit
    rank promotion, so the code runs under ``jax_numpy_rank_promotion="raise"``)."""
    xp = xp_of(like)
    v = xp.asarray(values, dtype=like.dtype)
    return v.reshape((1,) * (like.ndim - 1) + v.shape)


def _normalize(v, xp, axis=-1):
    n = xp.linalg.norm(v, axis=axis, keepdims=True)
    return v / xp.maximum(n, _EPS)


def quat_mul(q1, q2):
    """Hamilton product q1 * q2 (apply q2 first, then q1). [..., 4] x [..., 4] -> [..., 4]."""
    xp = xp_of(q1, q2)
    w1, x1, y1, z1 = (q1[..., i] for i in range(4))
    w2, x2, y2, z2 = (q2[..., i] for i in range(4))
    return xp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conj(q):
    """Conjugate (the inverse of a unit quaternion)."""
    return q * trailing([1.0, -1.0, -1.0, -1.0], q)


def axis_angle_to_quat(aa):
    """Rotation vectors [..., 3] (radians) -> unit quaternions [..., 4] (w >= 0)."""
    xp = xp_of(aa)
    angle2 = xp.sum(aa * aa, axis=-1, keepdims=True)
    small = angle2 < 1e-8
    # The sqrt of the squared norm is only taken where it is safe, so gradients stay finite at zero; near
    # zero, Taylor series of cos(a/2) and sin(a/2)/a are used.
    angle = xp.sqrt(xp.where(small, xp.ones_like(angle2), angle2))
    w = xp.where(small, 1.0 - angle2 / 8.0, xp.cos(0.5 * angle))
    k = xp.where(small, 0.5 - angle2 / 48.0, xp.sin(0.5 * angle) / angle)
    return xp.concatenate([w, aa * k], axis=-1)


def quat_to_axis_angle(q):
    """Unit quaternions [..., 4] -> rotation vectors [..., 3] with angle in [0, pi]."""
    xp = xp_of(q)
    q = xp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    s = xp.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * xp.arctan2(s, w)
    small = s < 1e-6
    safe_s = xp.where(small, xp.ones_like(s), s)
    k = xp.where(small, 2.0 / xp.maximum(w, _EPS), angle / safe_s)
    return v * k


def quat_to_matrix(q):
    """Unit quaternions [..., 4] -> rotation matrices [..., 3, 3]."""
    xp = xp_of(q)
    q = _normalize(q, xp)
    w, x, y, z = (q[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(m):
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] with w >= 0.

    Shepperd's method written branch-free: all four candidate formulas are computed and the best-conditioned
    one (largest denominator) is selected per element, so it is stable for every rotation and jittable.
    """
    xp = xp_of(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    t = xp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    r = xp.sqrt(xp.maximum(t, _EPS))  # 2|q_k| for the candidate's leading component
    cand = xp.stack(
        [
            xp.stack([r[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], axis=-1) / (2 * r[..., 0:1]),
            xp.stack([m21 - m12, r[..., 1] ** 2, m10 + m01, m02 + m20], axis=-1) / (2 * r[..., 1:2]),
            xp.stack([m02 - m20, m10 + m01, r[..., 2] ** 2, m21 + m12], axis=-1) / (2 * r[..., 2:3]),
            xp.stack([m10 - m01, m20 + m02, m21 + m12, r[..., 3] ** 2], axis=-1) / (2 * r[..., 3:4]),
        ],
        axis=-2,
    )  # [..., 4 candidates, 4]
    best = xp.argmax(t, axis=-1)
    onehot = (best[..., None] == trailing(np.arange(4), best[..., None])).astype(m.dtype)
    q = xp.sum(cand * onehot[..., None], axis=-2)
    q = _normalize(q, xp)
    return xp.where(q[..., :1] < 0, -q, q)


def axis_angle_to_matrix(aa):
    """Rotation vectors [..., 3] -> rotation matrices [..., 3, 3]."""
    return quat_to_matrix(axis_angle_to_quat(aa))


def matrix_to_rot6d(m):
    """Rotation matrices [..., 3, 3] -> 6D [..., 6] = (first column, second column)."""
    xp = xp_of(m)
    return xp.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6):
    """6D [..., 6] -> rotation matrices [..., 3, 3] by Gram-Schmidt (any non-degenerate input is valid)."""
    xp = xp_of(d6)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = _normalize(a1, xp)
    b2 = _normalize(a2 - xp.sum(b1 * a2, axis=-1, keepdims=True) * b1, xp)
    b3 = xp.cross(b1, b2)
    return xp.stack([b1, b2, b3], axis=-1)


def quat_to_rot6d(q):
    return matrix_to_rot6d(quat_to_matrix(q))


def yaw_matrix(yaw):
    """Rotation about +y by ``yaw`` radians: [...] -> [..., 3, 3]. Maps local +Z to (sin yaw, 0, cos yaw)."""
    xp = xp_of(yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    z, o = xp.zeros_like(yaw), xp.ones_like(yaw)
    return xp.stack([xp.stack([c, z, s], -1), xp.stack([z, o, z], -1), xp.stack([-s, z, c], -1)], axis=-2)


def heading_of(m):
    """Yaw (radians) of the forward axis (local +Z) of rotation matrices [..., 3, 3] -> [...].

    The forward axis is projected onto the ground plane; heading 0 faces world +Z, pi/2 faces world +X.
    """
    xp = xp_of(m)
    return xp.arctan2(m[..., 0, 2], m[..., 2, 2])


def rotate_y(v, yaw):
    """Rotate vectors [..., 3] about +y by ``yaw`` [...] (broadcast over the leading axes)."""
    xp = xp_of(v, yaw)
    c, s = xp.cos(yaw)[..., None], xp.sin(yaw)[..., None]
    x, y, z = v[..., 0:1], v[..., 1:2], v[..., 2:3]
    return xp.concatenate([c * x + s * z, y, -s * x + c * z], axis=-1)
