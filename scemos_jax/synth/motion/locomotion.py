"""Walking of the motion builder: footprints along the (corner-rounded) path, alternating left and right, with
the body's stride and cadence, and the pelvis and posture channels keyed on the footfalls; sharp corners are
walked as stop, turn on the spot, go on, and very short moves as re-planting steps."""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter1d

from scemos_jax.motion import FPS
from scemos_jax.synth.motion.kinematics import _SIDE_SIGN, LEFT, RIGHT, _fwd, _keys, _left, _smooth, _wrap
from scemos_jax.synth.motion.stepping import _MIN_CLEARANCE, _Stepping

_SHARP_CORNER = 1.75  # rad, path corners sharper than this are walked as stop - turn - go
_PATH_SIGMA = 0.15  # m, Gaussian rounding of walking-path corners


class _Locomotion(_Stepping):
    """Walking along a path."""

    def walk(self, path, speed):
        b, rng = self.body, self.rng
        x0 = np.asarray(self.last["xz"])
        pts = np.asarray(path, np.float64)
        if np.linalg.norm(pts[0] - x0) > 0.05:
            pts = np.vstack([x0, pts])
        else:
            pts = pts.copy()
            pts[0] = x0
        keep = np.append(True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6)
        pts = pts[keep]
        # a sharp turn (more than ~100 degrees within half a metre) is walked as stop, turn on the spot, go on
        split = _sharp_turn(pts)
        if split is not None:
            a, b_ = split
            return self.walk(a, speed) + self.walk(b_, speed)
        total = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0
        if total < 0.35:
            heading = float(self.last["yaw"])
            targets = self._stance(pts[-1], heading, b.stance_width, direction=None)
            return self.shuffle(
                targets,
                pts[-1],
                heading,
                step_time=b.shuffle_step_time,
                max_len=0.4,
                max_angle=b.turn_step_angle,
                clearance=_MIN_CLEARANCE,
            )
        ss, dense, hs = _smooth_path(pts, sigma=_PATH_SIGMA)
        total = float(ss[-1])
        i0 = int(np.searchsorted(ss, min(0.4, total / 2)))
        h_start = math.atan2(dense[i0, 0] - dense[0, 0], dense[i0, 1] - dense[0, 1])
        n_turn = 0
        if abs(float(_wrap(h_start - self.last["yaw"]))) > 0.6:
            n_turn = self.turn(h_start)
        h0 = float(self.last["yaw"])
        hs = hs + 2 * np.pi * np.round((h0 - hs[0]) / (2 * np.pi))

        def at(s):
            s = np.asarray(s, np.float64)
            sc = np.clip(s, 0, total)
            p = np.stack([np.interp(sc, ss, dense[:, 0]), np.interp(sc, ss, dense[:, 1])], -1)
            h = np.interp(sc, ss, hs)
            return p + (s - sc)[..., None] * _fwd(h), h

        v = (speed if speed is not None else b.walk_speed) * rng.uniform(0.93, 1.07)
        ls_nom = b.step_length * math.sqrt(v / b.walk_speed)
        f0 = 0.6
        m = max(1, round(total / ls_nom + 1 - f0))
        ls = total / (m - 1 + f0)
        ts = float(np.clip(ls / v, 0.36, 0.85))
        d = b.duty
        width = b.step_width
        # footprints k = 0..m-2 evenly spaced along the path, m-1 and m (closing) the end stance; at mid-stance
        # the pelvis is a little ahead of the stance ankle, which balances the reach at landing and toe-off
        foot_s = ls * (np.arange(m) + f0) - self.ankle_back
        s_mid = np.minimum(ls * (np.arange(m) + f0) + 0.13 * ls, total)
        cur = [self.feet[LEFT][-1], self.feet[RIGHT][-1]]
        fwd0 = _fwd(h0)
        behind = [float((c.xz - x0) @ fwd0) for c in cur]
        first = int(np.argmin(behind)) if abs(behind[0] - behind[1]) > 0.02 else int(rng.integers(2))
        t_shift = rng.uniform(0.12, 0.22)
        tau0 = t_shift + (2 - d) * ts
        tau = tau0 + ts * np.arange(m + 1)
        end_xz, end_h = at(total)
        end_stance = self._stance(end_xz, float(end_h), b.stance_width * 0.5 + width * 0.5, direction=_fwd(end_h))
        prints = []  # (side, xz, yaw, support)
        for k in range(m + 1):
            side = first if k % 2 == 0 else 1 - first
            if k >= m - 1:
                xz, yaw, sup = end_stance[side]
            else:
                p, h = at(foot_s[k])
                sgn = _SIDE_SIGN[side]
                xz = p + _left(h) * (sgn * width / 2)
                yaw = float(h) + sgn * b.toe_out
                xz, sup = self._settle(side, xz, yaw, _fwd(h))
            prints.append((side, xz, yaw, sup))
        # schedule: initial feet lift at t_shift (first) and tau_{-1} + d ts (second)
        lifts = {-2: t_shift, -1: tau0 - ts + d * ts}
        for k in range(m + 1):
            side, xz, yaw, sup = prints[k]
            lift_t = lifts[k - 2]
            land_t = tau[k] - d * ts
            clear = b.swing_clearance * (0.7 if k >= m else 1.0)
            self.step(
                side, xz, yaw, sup, lift_t, land_t, toe_off=b.toe_off if k < m else 0.4 * b.toe_off, clearance=clear
            )
            lifts[k] = tau[k] + d * ts
        land_m = tau[m] - d * ts
        t_end = land_m + rng.uniform(0.2, 0.35)
        nf = self.frames(t_end)
        tt = np.arange(1, nf + 1) / FPS
        # pelvis arc length: through the mid-stance keys, at rest at both ends
        kt = [-0.5, 0.0, *tau[: m - 1], tau[m - 1] if m > 1 else land_m, t_end, t_end + 0.5]
        ks = [0.0, 0.0, *s_mid[: m - 1], total, total, total]
        s_t = _keys(kt, ks, tt)
        spd = np.gradient(s_t, 1.0 / FPS)
        ramp = np.clip(spd / v, 0.0, 1.0)
        p_t, h_t = at(s_t)
        # heading: blend from the current heading into the path direction over the first step
        h_t = h_t + (h0 - hs[0]) * (1 - _smooth(tt / max(tau0, 0.2)))
        # oscillations keyed on footfalls (yaw, arms) and mid-swings (sway, roll)
        sides = [p[0] for p in prints]
        land_times = [tau[k] - d * ts for k in range(m + 1)]
        mid_times = [0.5 * (lifts[k - 2] + land_times[k]) for k in range(m + 1)]
        kt_l = [0.0, *land_times, t_end]
        yaw_osc = _keys(kt_l, [0.0, *[-_SIDE_SIGN[s] * b.pelvis_yaw_swing for s in sides[:-1]], 0.0, 0.0], tt)
        kl, kr = self._arm_keys(sides[:-1], b.arm_swing * min(1.0, v / 1.1) ** 0.5)
        arm_l = _keys(kt_l, [0.0, *kl, 0.0, 0.0], tt)
        arm_r = _keys(kt_l, [0.0, *kr, 0.0, 0.0], tt)
        km = [0.0, *mid_times, t_end]
        stance_sides = [1 - s for s in sides]
        sway = _keys(km, [0.0, *[_SIDE_SIGN[s] * b.pelvis_sway for s in stance_sides], 0.0], tt)
        roll = _keys(km, [0.0, *[_SIDE_SIGN[s] * b.pelvis_roll_swing for s in stance_sides], 0.0], tt)
        bob_t = [0.0]
        bob_v = [0.0]
        for k in range(m):
            bob_t += [tau[k] - 0.5 * ts, tau[k]]
            bob_v += [-b.pelvis_bob, b.pelvis_bob]
        bob_t += [land_m, t_end]
        bob_v += [-0.5 * b.pelvis_bob, 0.0]
        order = np.argsort(bob_t, kind="stable")
        bob = _keys(np.asarray(bob_t)[order], np.asarray(bob_v)[order], tt) * ramp
        n_l = _left(h_t)
        self.emit(
            nf,
            xz=p_t + n_l * sway[:, None],
            yaw=h_t + yaw_osc,
            roll=roll,
            bend=-0.8 * roll,
            twist=-1.1 * yaw_osc,
            arm_l=arm_l,
            arm_r=arm_r,
            y_rel=self.stand_h - b.walk_crouch * ramp + bob,
            lean=b.torso_lean * ramp,
        )
        return n_turn + nf


def _sharp_turn(pts, window=0.25):
    """Splits a polyline [K, 2] at its first sharp turn (heading change over +-``window`` metres above
    _SHARP_CORNER): (before, after) polylines sharing the corner point, or None."""
    if len(pts) < 3:
        return None
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    step = 0.05
    n = math.ceil(s[-1] / step) + 1
    if n < 3:
        return None
    sd = np.linspace(0.0, s[-1], n)
    dense = np.stack([np.interp(sd, s, pts[:, 0]), np.interp(sd, s, pts[:, 1])], -1)
    d = np.diff(dense, axis=0)
    hd = np.unwrap(np.arctan2(d[:, 0], d[:, 1]))  # heading of segment j (from point j to j + 1)
    w = max(1, round(window / step))
    j = np.arange(len(hd))
    change = np.abs(hd[np.minimum(j + w, len(hd) - 1)] - hd[np.maximum(j - w, 0)])
    sharp = np.flatnonzero(change > _SHARP_CORNER)
    if len(sharp) == 0:
        return None
    # the corner: the vertex with the largest turn inside the first sharp stretch
    stretch = sharp[: int(np.argmax(np.diff(np.append(sharp, 10**9)) > 1)) + 1]
    turn = np.abs(np.diff(hd))
    k = int(stretch[np.argmax(turn[np.clip(stretch, 0, len(turn) - 1)])]) + 1
    return dense[: k + 1], dense[k:]


def _smooth_path(pts, sigma):
    """Arc length [N], points [N, 2] and unwrapped heading [N] of the polyline ``pts`` resampled every 2 cm
    with its corners rounded by a Gaussian of ``sigma`` metres (end points and end directions kept)."""
    spacing = 0.02
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(3, math.ceil(s[-1] / spacing) + 1)
    sd = np.linspace(0.0, s[-1], n)
    dense = np.stack([np.interp(sd, s, pts[:, 0]), np.interp(sd, s, pts[:, 1])], -1)
    sig = min(sigma / spacing, n / 3)
    pad = int(4 * sig) + 1
    ext = np.pad(dense, ((pad, pad), (0, 0)), mode="reflect", reflect_type="odd")
    sm = gaussian_filter1d(ext, sig, axis=0, mode="nearest")[pad:-pad]
    sm[0], sm[-1] = dense[0], dense[-1]
    seg = np.linalg.norm(np.diff(sm, axis=0), axis=1)
    s2 = np.concatenate([[0.0], np.cumsum(seg)])
    n2 = max(3, math.ceil(s2[-1] / spacing) + 1)
    ss = np.linspace(0.0, s2[-1], n2)
    out = np.stack([np.interp(ss, s2, sm[:, 0]), np.interp(ss, s2, sm[:, 1])], -1)
    d = np.gradient(out, axis=0)
    hs = np.unwrap(np.arctan2(d[:, 0], d[:, 1]))
    return ss, out, hs
