"""Sitting down and standing up in the motion builder: re-planting steps round to the seated heading with the
feet on the floor in front of the seat, then the pelvis lowered onto the seat while the trunk leans forward and
back and the hands settle on the thighs; standing up reverses it to the spot the sitting started from."""

from __future__ import annotations

import math

import numpy as np

from scemos_jax.skeleton import ANKLE_HEIGHT
from scemos_jax.synth.motion.actions import SEAT_PELVIS_OFFSET, SEAT_PELVIS_RANGE, SitDown
from scemos_jax.synth.motion.core import _Footprint
from scemos_jax.synth.motion.kinematics import _HIP, _KNEE, _fwd, _minjerk, _smooth, _wrap
from scemos_jax.synth.motion.stepping import _MIN_CLEARANCE, _Stepping


class _Sitting(_Stepping):
    """Sitting down onto a seat and standing up from it."""

    def sit_down(self, act: SitDown, where):
        b, rng = self.body, self.rng
        seat = np.asarray(act.seat_pelvis_xyz, np.float64)
        h = float(act.heading)
        y_seat = float(seat[1])
        if not SEAT_PELVIS_RANGE[0] <= y_seat - act.seat_height <= SEAT_PELVIS_RANGE[1]:
            raise ValueError(
                f"{where}: seat_pelvis_xyz y {y_seat:.3f} m must be {SEAT_PELVIS_RANGE[0]}-{SEAT_PELVIS_RANGE[1]} m "
                f"above seat_height {act.seat_height:.3f} m (the rooms use {SEAT_PELVIS_OFFSET})"
            )
        seat_xz = seat[[0, 2]]
        # the seat's front edge along the seated heading; a pelvis far behind it slides forward so that the
        # knees pass the edge (thighs over the seat would have to stay above it with the feet on the floor)
        dist = np.arange(0.0, 1.5, 0.01)
        line = seat_xz[None, :] + dist[:, None] * _fwd(h)[None, :]
        tops = self.surface(line[:, 0], line[:, 1])
        if abs(tops[0] - act.seat_height) > 0.03:
            raise ValueError(
                f"{where}: the surface under seat_pelvis_xyz is {tops[0]:.3f} m high, not seat_height "
                f"{act.seat_height:.3f} m"
            )
        off_seat = np.flatnonzero(tops < act.seat_height - 0.05)
        if len(off_seat) == 0:
            raise ValueError(f"{where}: the seat has no front edge within 1.5 m along heading {h:.2f}")
        edge = float(dist[off_seat[0]])
        thigh = float(np.linalg.norm(self.off[_KNEE[0]]))
        seat_xz = seat_xz + _fwd(h) * max(0.0, edge - 0.7 * thigh)
        edge = min(edge, 0.7 * thigh)
        hip_y = y_seat + float(self.off[_HIP[0], 1])
        floor = float(self.surface(*(seat_xz + _fwd(h) * b.sit_feet_forward)))
        vert = hip_y - (floor + ANKLE_HEIGHT)
        reach = 0.95 * self.leg_len
        if vert > reach - 0.03:
            raise ValueError(
                f"{where}: seat_height {act.seat_height:.3f} m is too high for this body (the feet cannot reach "
                f"the floor; at most {act.seat_height + reach - 0.03 - vert:.2f} m)"
            )
        df = max(min(b.sit_feet_forward, math.sqrt(max(reach**2 - vert**2, 0.0)) * 0.95), edge + 0.1)
        # the pelvis stands this far ahead of the seat before lowering (over the ankles)
        accept = lambda top: top < act.seat_height - 0.05  # noqa: E731
        stand_xz = seat_xz + _fwd(h) * (df + self.ankle_back)
        targets = self._stance(stand_xz, h, b.sit_feet_width, direction=_fwd(h), only_forward=True, accept=accept)
        if max(t[2] for t in targets) > act.seat_height - 0.05:
            raise ValueError(f"{where}: no floor to stand on in front of the seat at {tuple(np.round(seat, 3))}")
        stand_xz, _ = self._pelvis_over(
            _Footprint(targets[0][0], targets[0][1], 0, 0), _Footprint(targets[1][0], targets[1][1], 0, 0)
        )
        n1 = self.shuffle(
            targets,
            stand_xz,
            h,
            step_time=b.shuffle_step_time,
            max_len=0.45,
            max_angle=b.turn_step_angle,
            clearance=_MIN_CLEARANCE,
        )
        # descent
        level = self.support_level()
        y0 = level + float(self.last["y_rel"])
        dur = b.sit_time * rng.uniform(0.9, 1.1)
        n = self.frames(dur)
        u = np.arange(1, n + 1) / n
        x_start = np.asarray(self.last["xz"])
        ph = _minjerk((u - 0.05) / 0.85)
        pv = _minjerk(u / 0.9)
        bump = np.sin(np.pi * np.clip(u / 0.85, 0, 1)) ** 2 * b.sit_lean
        p0, l0 = float(self.last["pitch"]), float(self.last["lean"])
        p_seat = 0.0
        su = _smooth(u)
        self.emit(
            n,
            xz=x_start + (seat_xz - x_start) * ph[:, None],
            y_abs=y0 + (y_seat - y0) * pv,
            m_abs=_smooth(u / 0.15),
            yaw=float(self.last["yaw"]) + _wrap(h - self.last["yaw"]) * su,
            pitch=p0 + (p_seat - p0) * su + 0.6 * bump,
            lean=l0 + (b.seated_slouch - l0) * su + 0.4 * bump,
            roll=float(self.last["roll"]) * (1 - su),
            hands=_smooth((u - 0.35) / 0.6),
            arm_l=float(self.last["arm_l"]) * (1 - _smooth(u / 0.3)),
            arm_r=float(self.last["arm_r"]) * (1 - _smooth(u / 0.3)),
            seated=(pv >= 1.0).astype(np.float64),
        )
        settle = self.frames(rng.uniform(0.25, 0.5))
        self.emit(settle, seated=np.ones(settle))
        self.seat = dict(
            xz=seat_xz,
            y=y_seat,
            stand_xz=stand_xz,
            level=level,
            pitch=p0,
            lean=l0,
            seat_height=float(act.seat_height),
        )
        return n1 + n + settle

    def stand_up(self):
        b, rng = self.body, self.rng
        s = self.seat
        dur = b.stand_time * rng.uniform(0.9, 1.1)
        n = self.frames(dur)
        u = np.arange(1, n + 1) / n
        ph = _minjerk(u / 0.65)
        pv = _minjerk((u - 0.2) / 0.8)
        bump = np.sin(np.pi * np.clip(u / 0.75, 0, 1)) ** 2 * b.sit_lean
        x_start = np.asarray(self.last["xz"])
        p_start, l_start = float(self.last["pitch"]), float(self.last["lean"])
        su = _smooth(u)
        y_stand = s["level"] + self.stand_h
        self.emit(
            n,
            xz=x_start + (s["stand_xz"] - x_start) * ph[:, None],
            y_abs=s["y"] + (y_stand - s["y"]) * pv,
            m_abs=1 - _smooth((u - 0.85) / 0.15),
            y_rel=np.full(n, self.stand_h),
            pitch=p_start + (s["pitch"] - p_start) * su + 0.6 * bump,
            lean=l_start + (s["lean"] - l_start) * su + 0.4 * bump,
            hands=1 - _smooth(u / 0.35),
            seated=np.zeros(n),  # the pelvis leaves the seat at once
        )
        self.seat = None
        return n
