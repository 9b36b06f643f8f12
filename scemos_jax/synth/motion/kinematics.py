"""Small numerical helpers of the motion synthesiser, on NumPy arrays (float64, vectorised over frames):
angle wrapping, easing curves, monotone keyframe interpolation, heading vectors, rotations about the axes, and
the analytic two-bone IK of the legs and arms; with the skeleton's limb joint indices (left, right)."""

from __future__ import annotations

import numpy as np

from scemos_jax import rotations as R
from scemos_jax.skeleton import JOINT

# Legs are solved to at most REACH of their full length (exact); beyond it the IK distance is softly clamped.
_REACH = 0.99
_REACH_HARD = 0.999

LEFT, RIGHT = 0, 1
_SIDE_SIGN = (1.0, -1.0)  # left is local +X
_HIP = (JOINT["left_hip"], JOINT["right_hip"])
_KNEE = (JOINT["left_knee"], JOINT["right_knee"])
_ANKLE = (JOINT["left_ankle"], JOINT["right_ankle"])
_FOOT = (JOINT["left_foot"], JOINT["right_foot"])
_COLLAR = (JOINT["left_collar"], JOINT["right_collar"])
_SHOULDER = (JOINT["left_shoulder"], JOINT["right_shoulder"])
_ELBOW = (JOINT["left_elbow"], JOINT["right_elbow"])
_WRIST = (JOINT["left_wrist"], JOINT["right_wrist"])
_SPINE = (JOINT["spine1"], JOINT["spine2"], JOINT["spine3"])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _minjerk(x):
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x * x)


def _hermite(u, m0, m1):
    """Cubic from 0 to 1 on u in [0, 1] with end slopes m0, m1 (in units of the mean slope)."""
    u2, u3 = u * u, u * u * u
    return (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) + (u3 - u2) * m1


def _keys(t_keys, v_keys, t):
    """Monotone cubic (PCHIP, Fritsch-Carlson) through keyframes ``v_keys`` [K, ...] at times ``t_keys`` [K],
    held constant outside them: no overshoot, zero slope at local extrema. Coincident times keep the last key."""
    tk = np.asarray(t_keys, np.float64)
    vk = np.asarray(v_keys, np.float64)
    keep = np.append(np.diff(tk) > 1e-6, True)
    tk, vk = tk[keep], vk[keep]
    t = np.asarray(t, np.float64)
    if len(tk) == 1:
        return np.broadcast_to(vk[0], (len(t), *vk.shape[1:])).copy()
    flat = vk.reshape(len(tk), -1)
    h = np.diff(tk)[:, None]
    delta = np.diff(flat, axis=0) / h
    m = np.zeros_like(flat)
    if len(tk) > 2:
        w1, w2 = 2 * h[1:] + h[:-1], h[1:] + 2 * h[:-1]
        d0, d1 = delta[:-1], delta[1:]
        same = (d0 * d1) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = (w1 + w2) / (w1 / d0 + w2 / d1)
        m[1:-1] = np.where(same, hm, 0.0)

    def end(h0, h1, d0, d1):  # one-sided three-point end slope, shape-preserving
        d = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        d = np.where(np.sign(d) != np.sign(d0), 0.0, d)
        return np.where((np.sign(d0) != np.sign(d1)) & (np.abs(d) > np.abs(3 * d0)), 3 * d0, d)

    if len(tk) > 2:
        m[0] = end(h[0], h[1], delta[0], delta[1])
        m[-1] = end(h[-1], h[-2], delta[-1], delta[-2])
    else:
        m[0] = m[-1] = delta[0]
    tc = np.clip(t, tk[0], tk[-1])
    i = np.clip(np.searchsorted(tk, tc, side="right") - 1, 0, len(tk) - 2)
    hh = h[i]
    u = ((tc - tk[i]) / hh[:, 0])[:, None]
    u2, u3 = u * u, u * u * u
    out = (2 * u3 - 3 * u2 + 1) * flat[i] + (u3 - 2 * u2 + u) * hh * m[i] + (-2 * u3 + 3 * u2) * flat[i + 1]
    out = out + (u3 - u2) * hh * m[i + 1]
    return out.reshape(len(t), *vk.shape[1:])


def _fwd(h):
    h = np.asarray(h, np.float64)
    return np.stack([np.sin(h), np.cos(h)], axis=-1)


def _left(h):
    h = np.asarray(h, np.float64)
    return np.stack([np.cos(h), -np.sin(h)], axis=-1)


def _rx(a):
    a = np.asarray(a, np.float64)
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rz(a):
    a = np.asarray(a, np.float64)
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _ry(a):
    return R.yaw_matrix(np.asarray(a, np.float64))


def _mv(m, v):
    return np.einsum("...ij,...j->...i", m, v)


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _frame(a, b):
    """Rotation [..., 3, 3] whose columns are a, the part of b orthogonal to a, and their cross product."""
    e1 = _unit(a)
    e2 = _unit(b - np.sum(b * e1, -1, keepdims=True) * e1)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)


def _align(p, q):
    """Smallest rotation [..., 3, 3] taking unit vectors p to q (never anti-parallel here)."""
    k = np.cross(p, q)
    c = np.sum(p * q, -1)[..., None, None]
    kx = np.zeros((*k.shape[:-1], 3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx = kx - np.swapaxes(kx, -1, -2)
    return np.eye(3) + kx + kx @ kx / (1.0 + np.maximum(c, -1 + 1e-9))


def _two_bone_ik(root, parent_rot, a, b, target, pole, rest_pole):
    """Analytic two-bone IK.

    root [T, 3] world position of the first joint, parent_rot [T, 3, 3] global rotation of its parent, a / b
    rest offsets of the middle and end joints (parent-frame vectors), target [T, 3] for the end joint, pole
    [T, 3] world direction the middle joint bends towards, rest_pole [3] that direction in the rest pose.
    Targets beyond _REACH of the chain length are softly clamped (never a kink). Returns the local rotations of
    the first and middle joints and the global rotation of the middle joint.
    """
    l1, l2 = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    d_vec = target - root
    d = np.linalg.norm(d_vec, axis=-1)
    u = d_vec / np.maximum(d, 1e-9)[:, None]
    r0, r1 = _REACH * (l1 + l2), _REACH_HARD * (l1 + l2)
    dc = np.where(d > r0, r0 + (r1 - r0) * np.tanh((d - r0) / (r1 - r0)), d)
    dc = np.maximum(dc, abs(l1 - l2) + 0.02)
    x = (l1 * l1 - l2 * l2 + dc * dc) / (2 * dc)
    h = np.sqrt(np.maximum(l1 * l1 - x * x, 0.0))
    v = _unit(pole - np.sum(pole * u, -1, keepdims=True) * u)
    mid = root + x[:, None] * u + h[:, None] * v
    end = root + dc[:, None] * u
    g1 = _frame(mid - root, pole) @ _frame(a, rest_pole).T
    g2 = _align(_unit(_mv(g1, b)), _unit(end - mid)) @ g1
    return np.swapaxes(parent_rot, -1, -2) @ g1, np.swapaxes(g1, -1, -2) @ g2, g2
