"""The global pass of the motion builder (steps 3 and 4 of :mod:`scemos_jax.synth.motion`): from the planned
footprints and channels, the pelvis height over the supporting feet, the heel roll of planted feet the leg can
no longer reach, a smooth pelvis dip wherever a planted foot is still out of reach, the swing arcs between
footprints that clear the surfaces, two-bone IK of the legs and arms, the spine, neck and head rotations, and
the forward kinematics, surfaces and foot contacts of the returned :class:`~scemos_jax.synth.motion.SynthMotion`."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from scemos_jax import rotations as R
from scemos_jax.motion import FPS, foot_contacts
from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_HEIGHT, FOOT_JOINTS, JOINT, NUM_JOINTS, forward_kinematics
from scemos_jax.synth.motion.actions import SynthMotion
from scemos_jax.synth.motion.core import _CHANNELS, _HEEL_BACK, _MAX_RISE, _BuilderCore
from scemos_jax.synth.motion.kinematics import (
    _ANKLE,
    _COLLAR,
    _ELBOW,
    _FOOT,
    _HIP,
    _KNEE,
    _REACH,
    _SHOULDER,
    _SIDE_SIGN,
    _SPINE,
    _WRIST,
    LEFT,
    RIGHT,
    _fwd,
    _hermite,
    _mv,
    _rx,
    _ry,
    _rz,
    _smooth,
    _two_bone_ik,
    _unit,
    _wrap,
)

_MAX_HEEL_RISE = 1.0  # rad, largest roll of a planted foot about its ball
_HEEL_RATE = 3.2  # rad/s, slowest heel rise once the heel leaves the ground (the ankle moves > 0.35 m/s)


class _Solver(_BuilderCore):
    """The global pass: planned footprints and channels -> SynthMotion."""

    def solve(self) -> SynthMotion:
        b = self.body
        T = self.t + 1
        ch = {k: np.concatenate(v, axis=0) for k, v in self.ch.items()}
        ch = {k: (v if _CHANNELS[k] > 1 else v[:, 0]) for k, v in ch.items()}
        off = self.off
        for side in (LEFT, RIGHT):
            self.feet[side][-1].lift = T - 1
        pl = [self._planted(side, T) for side in (LEFT, RIGHT)]

        # support level of the pelvis: mean height of the planted feet, smoothed
        hts = np.stack([p["support"] for p in pl], 0)  # [2, T], NaN while swinging
        valid = np.any(~np.isnan(hts), axis=0)
        raw = np.nanmean(np.where(valid[None], hts, 0.0), axis=0)
        raw = np.interp(np.arange(T), np.flatnonzero(valid), raw[valid])
        level = gaussian_filter1d(raw, 3.0, mode="nearest")

        m = np.clip(ch["m_abs"], 0, 1)
        rp = _ry(ch["yaw"]) @ _rx(ch["pitch"]) @ _rz(ch["roll"])  # [T, 3, 3]
        drop = np.zeros(T)
        for it in range(6):
            y = (1 - m) * (level + ch["y_rel"] - drop) + m * ch["y_abs"]
            pelvis = np.stack([ch["xz"][:, 0], y, ch["xz"][:, 1]], -1)
            hips = [pelvis + _mv(rp, off[_HIP[s]]) for s in (LEFT, RIGHT)]
            need = np.zeros(T)
            for s in (LEFT, RIGHT):
                self._roll(s, pl[s], hips[s])
                need = np.maximum(need, self._deficit(pl[s], hips[s]))
            need *= 1 - m
            if need.max() < 2e-4 or it == 5:
                break
            # a smooth dip that covers each deficit (the max filter widens it before the blur)
            drop += gaussian_filter1d(maximum_filter1d(need, size=7, mode="nearest"), 2.0, mode="nearest") * 1.1
        ankle, g_ankle = self._swings(pl)

        # --- rotations
        loc = np.tile(np.eye(3), (T, NUM_JOINTS, 1, 1))
        loc[:, 0] = rp
        spine_w = (0.4, 0.35, 0.25)
        tt = np.arange(T) / FPS
        breath = 0.012 * np.sin(2 * np.pi * b.breath_rate * tt + 1.3)
        for i, j in enumerate(_SPINE):
            lean = ch["lean"] * spine_w[i] + (breath if j == JOINT["spine3"] else 0.0)
            loc[:, j] = _ry(ch["twist"] / 3) @ _rx(lean) @ _rz(ch["bend"] / 3)
        # keep the gaze roughly level
        trunk = ch["pitch"] + ch["lean"]
        loc[:, JOINT["neck"]] = _ry(0.4 * ch["head_yaw"]) @ _rx(-0.25 * trunk)
        loc[:, JOINT["head"]] = _ry(0.6 * ch["head_yaw"]) @ _rx(-0.25 * trunk)
        for s in (LEFT, RIGHT):
            yaw_pelvis_foot = np.arctan2(
                np.sin(ch["yaw"]) + 1.5 * np.sin(pl[s]["yaw_all"]), np.cos(ch["yaw"]) + 1.5 * np.cos(pl[s]["yaw_all"])
            )
            pole = np.concatenate([_fwd(yaw_pelvis_foot), np.zeros((T, 1))], -1)[:, [0, 2, 1]]
            l1, l2, g_knee = _two_bone_ik(
                hips[s], rp, off[_KNEE[s]], off[_ANKLE[s]], ankle[s], pole, np.array([0.0, 0.0, 1.0])
            )
            loc[:, _HIP[s]], loc[:, _KNEE[s]] = l1, l2
            loc[:, _ANKLE[s]] = np.swapaxes(g_knee, -1, -2) @ g_ankle[s]
        pos1, glob1 = forward_kinematics(loc, pelvis, off)
        # arms
        heading_arm = ch["yaw"] + ch["twist"]
        rh = _ry(heading_arm)
        for s in (LEFT, RIGHT):
            sg = _SIDE_SIGN[s]
            a_off, f_off = off[_ELBOW[s]], off[_WRIST[s]]
            arm_len = float(np.linalg.norm(a_off) + np.linalg.norm(f_off))
            swing = ch["arm_l"] if s == LEFT else ch["arm_r"]
            d0 = _unit(np.array([0.07 * sg, -1.0, 0.03]))
            d_loc = _mv(_rx(-swing), np.broadcast_to(d0, (T, 3)))
            flex = b.elbow_bend + 0.6 * np.maximum(swing, 0.0)
            hang = pos1[:, _SHOULDER[s]] + _mv(rh, d_loc) * (arm_len * np.cos(flex / 2))[:, None]
            hip_p, knee_p = pos1[:, _HIP[s]], pos1[:, _KNEE[s]]
            # the wrist joint sits above the thigh, the (unmodelled) hand reaching on towards the knee
            thigh = hip_p + 0.45 * (knee_p - hip_p) + np.array([0.0, 0.06, 0.0]) + _mv(rh, np.array([0.03 * sg, 0, 0]))
            w = ch["hands"][:, None]
            target = (1 - w) * hang + w * thigh
            pole = _mv(rh, np.broadcast_to(_unit(np.array([0.15 * sg, -0.2, -1.0])), (T, 3)))
            l1, l2, _ = _two_bone_ik(
                pos1[:, _SHOULDER[s]], glob1[:, _COLLAR[s]], a_off, f_off, target, pole, np.array([0.0, 0.0, -1.0])
            )
            loc[:, _SHOULDER[s]], loc[:, _ELBOW[s]] = l1, l2

        q = R.matrix_to_quat(loc)
        flip = np.sign(np.sum(q[1:] * q[:-1], axis=-1))
        flip[flip == 0] = 1.0
        sign = np.concatenate([np.ones((1, NUM_JOINTS)), np.cumprod(flip, axis=0)], 0)
        q = (q * sign[..., None]).astype(np.float32)
        root = pelvis.astype(np.float32)
        pos, _ = forward_kinematics(
            R.quat_to_matrix(q.astype(np.float64)), root.astype(np.float64), off.astype(np.float32)
        )
        pos = pos.astype(np.float32)
        feet_xz = pos[:, list(FOOT_JOINTS)]
        support = self.surface(feet_xz[..., 0], feet_xz[..., 2]).astype(np.float32)
        contacts = foot_contacts(pos, surface_height=support).astype(np.float32)
        return SynthMotion(
            positions=pos,
            rotations=q,
            contacts=contacts,
            support=support,
            offsets=off.astype(np.float32),
            seated=ch["seated"] > 0.5,
            segments=tuple(self.segments),
        )

    def _planted(self, side, T):
        """Per-frame arrays of one foot: planted mask, flat ankle and ball of its footprint, yaw, support."""
        prints = self.feet[side]
        c = self.off[_FOOT[side]]
        idx = np.full(T, -1)
        for i, fp in enumerate(prints):
            idx[fp.land : fp.lift + 1] = i
        planted = idx >= 0
        xz = np.array([fp.xz for fp in prints])
        yaw = np.array([fp.yaw for fp in prints])
        sup = np.array([fp.support for fp in prints])
        ii = np.maximum(idx, 0)
        a0 = np.stack([xz[ii, 0], sup[ii] + ANKLE_HEIGHT, xz[ii, 1]], -1)
        ball = a0 + _mv(_ry(yaw[ii]), c)
        support = np.where(planted, sup[ii], np.nan)
        # scripted heel rise over the last frames before each lift-off
        script = np.zeros(T)
        for fp in prints[:-1]:
            if fp.toe_off > 0:
                nr = 3
                for j in range(nr + 1):
                    f = fp.lift - nr + j
                    if f >= fp.land:
                        script[f] = max(script[f], fp.toe_off * (j / nr) ** 1.5)
        # per-frame yaw for all frames (swing frames filled in _swings)
        return dict(
            idx=idx,
            planted=planted,
            a0=a0,
            ball=ball,
            yaw=yaw[ii],
            support=support,
            script=script,
            alpha=np.zeros(T),
            ankle=a0.copy(),
            yaw_all=yaw[ii].copy(),
            prints=prints,
            c=c,
        )

    def _foot_rot(self, yaw, alpha):
        return _ry(yaw) @ _rx(alpha)

    @staticmethod
    def _foot_vec(yaw, alpha, v):
        """``_foot_rot(yaw, alpha) @ v`` for a fixed vector v [3], without building matrices."""
        ca, sa, cy, sy = np.cos(alpha), np.sin(alpha), np.cos(yaw), np.sin(yaw)
        y = v[1] * ca - v[2] * sa
        z = v[1] * sa + v[2] * ca
        return np.stack([v[0] * cy + z * sy, y, -v[0] * sy + z * cy], -1)

    def _roll(self, side, p, hip):
        """Heel rise of the planted frames: the smallest roll about the ball that brings the ankle within reach
        of the hip (only for a foot behind the hip), at least the scripted toe-off."""
        r_t = _REACH * self.leg_len
        pl = p["planted"]
        a0, ball, yaw, c = p["a0"], p["ball"], p["yaw"], p["c"]
        behind = np.sum((a0 - hip)[:, [0, 2]] * _fwd(yaw), -1) < 0
        far = np.linalg.norm(a0 - hip, axis=-1) > r_t
        sel = np.flatnonzero(pl & behind & far)
        alpha = np.zeros(len(pl))
        if len(sel):
            lo, hi = np.zeros(len(sel)), np.full(len(sel), _MAX_HEEL_RISE)
            for _ in range(22):
                mid = 0.5 * (lo + hi)
                ank = ball[sel] - self._foot_vec(yaw[sel], mid, c)
                too_far = np.linalg.norm(ank - hip[sel], axis=-1) > r_t
                lo, hi = np.where(too_far, mid, lo), np.where(too_far, hi, mid)
            alpha[sel] = hi
        alpha = np.where(pl, np.maximum(alpha, p["script"]), 0.0)
        alpha = _ratchet(alpha, p["idx"], _HEEL_RATE / FPS, _MAX_HEEL_RISE)
        p["alpha"] = alpha
        p["ankle"] = np.where(pl[:, None], ball - self._foot_vec(yaw, alpha, c), p["a0"])

    def _deficit(self, p, hip):
        """Pelvis lowering (m) that would bring each planted ankle within reach."""
        r_t = _REACH * self.leg_len * 0.998
        a = p["ankle"]
        dh = np.linalg.norm((a - hip)[:, [0, 2]], axis=-1)
        vy = hip[:, 1] - a[:, 1]
        ok = np.sqrt(np.maximum(r_t**2 - dh**2, 0.0))
        need = np.maximum(vy - ok, 0.0)
        return np.where(p["planted"], np.minimum(need, 0.4), 0.0)

    def _swings(self, pl):
        """Swing trajectories between footprints (ankle position, foot rotation per frame) that clear the
        surface under the sole; returns ankle targets [T, 3] and foot rotations [T, 3, 3] per foot."""
        ankles, rots = [], []
        for side in (LEFT, RIGHT):
            p = pl[side]
            prints, c = p["prints"], p["c"]
            ankle = p["ankle"].copy()
            yaw_all = p["yaw"].copy()
            alpha_all = p["alpha"].copy()
            frames, sid, us, starts, ends = [], [], [], [], []
            for i in range(len(prints) - 1):
                a, bnd = prints[i].lift, prints[i + 1].land
                f = np.arange(a + 1, bnd)
                if len(f) == 0:
                    continue
                frames.append(f)
                sid.append(np.full(len(f), len(starts)))
                us.append((f - a) / (bnd - a))
                starts.append((ankle[a], yaw_all[a], alpha_all[a], prints[i].support))
                ends.append(
                    (
                        np.array([prints[i + 1].xz[0], prints[i + 1].support + ANKLE_HEIGHT, prints[i + 1].xz[1]]),
                        prints[i + 1].yaw,
                        prints[i + 1].clearance,
                    )
                )
            if frames:
                f = np.concatenate(frames)
                k = np.concatenate(sid)
                u = np.concatenate(us)
                a_l = np.array([s[0] for s in starts])[k]
                y_l = np.array([s[1] for s in starts])[k]
                al_l = np.array([s[2] for s in starts])[k]
                a_d = np.array([e[0] for e in ends])[k]
                y_d = np.array([e[1] for e in ends])[k]
                clr = np.array([e[2] for e in ends])[k]
                sup_l = np.array([s_[3] for s_ in starts])[k]
                # onto a higher surface the foot rises first, then moves over; down it moves over, then lowers
                rise = a_d[:, 1] - a_l[:, 1]
                up, down = a_d[:, 1] - ANKLE_HEIGHT - sup_l > 0.05, a_d[:, 1] - ANKLE_HEIGHT - sup_l < -0.05
                hz = np.where(up, _smooth((u - 0.3) / 0.7), np.where(down, _smooth(u / 0.7), _hermite(u, 0.5, 0.3)))
                hv = np.where(up, _smooth(u / 0.5), np.where(down, _smooth((u - 0.5) / 0.5), hz))
                xz = a_l[:, [0, 2]] + (a_d - a_l)[:, [0, 2]] * hz[:, None]
                base = a_l[:, 1] + rise * hv
                yaw = y_l + _wrap(y_d - y_l) * hz
                alpha = al_l * (1 - _smooth(u / 0.5)) - 0.12 * np.sin(np.pi * u) ** 2
                g = self._foot_rot(yaw, alpha)
                bump = 4 * u * (1 - u)
                # sole points relative to the ankle: heel, ball sole; and the ball joint
                heel = np.array([0.0, -ANKLE_HEIGHT, -_HEEL_BACK * self.leg_scale])
                ball_sole = c + np.array([0.0, -FOOT_HEIGHT, 0.0])
                rel = np.stack([np.zeros((len(f), 3)), _mv(g, heel), _mv(g, ball_sole), _mv(g, c)], 1)
                pts = np.stack([xz[:, 0], base, xz[:, 1]], -1)[:, None, :] + rel  # [n, 4, 3]
                top = self.surface(pts[..., 0], pts[..., 2])
                # a surface far above both footprints is an obstacle the path should have avoided, not a step:
                # lifting the foot over it would look worse than grazing it
                reach_top = np.maximum(sup_l, a_d[:, 1] - ANKLE_HEIGHT) + _MAX_RISE
                top = np.where(top > reach_top[:, None], -np.inf, top)
                # joints keep clear of the surface; the sole may graze an edge by a few cm (it is no joint)
                floor_req = np.array([ANKLE_HEIGHT - 0.02, -0.03, -0.02, FOOT_HEIGHT - 0.01])
                req = np.max(top + floor_req[None, :] - pts[..., 1], axis=1)
                # near lift-off and landing the foot is at its footprints, which are clear by construction
                ratio = np.where(bump > 0.2, np.maximum(req, 0.0) / np.maximum(bump, 1e-3), 0.0)
                need = np.zeros(len(starts))
                np.maximum.at(need, k, ratio)
                lift = np.maximum(clr, np.minimum(need[k] * 1.15 + np.where(need[k] > 0, 0.02, 0.0), 0.6))
                ankle[f] = np.stack([xz[:, 0], base + lift * bump, xz[:, 1]], -1)
                yaw_all[f] = yaw
                alpha_all[f] = alpha
            p["yaw_all"] = yaw_all
            ankles.append(ankle)
            rots.append(self._foot_rot(yaw_all, alpha_all))
        return ankles, rots


def _ratchet(alpha, idx, rate, cap):
    """Heel rise that, once started within a planted interval (same footprint ``idx``), keeps rising at least
    ``rate`` per frame: a slowly creeping heel would count as a sliding planted foot."""
    out = alpha.copy()
    prev, prev_i = 0.0, -2
    for t in np.flatnonzero(alpha > 1e-4):
        run = idx[t] == prev_i and prev > 0 and out[t - 1] > 0 if t > 0 else False
        lo = (prev + rate) if run else rate
        out[t] = min(max(alpha[t], lo), cap)
        prev, prev_i = out[t], idx[t]
    return out
