"""Re-planting steps of the motion builder: small steps that move the feet from one stance to another, used
to turn on the spot (:meth:`~_Stepping.turn`), for short repositioning moves and the steps in front of a seat
(:meth:`~_Stepping.shuffle`), and to step up onto or down from a platform or stairs (:meth:`~_Stepping.climb`,
one tread at a time)."""

from __future__ import annotations

import itertools
import math

import numpy as np

from scemos_jax.motion import FPS
from scemos_jax.synth.motion.core import _BuilderCore, _Footprint
from scemos_jax.synth.motion.kinematics import _SIDE_SIGN, LEFT, RIGHT, _fwd, _keys, _left, _smooth, _unit, _wrap

_MIN_CLEARANCE = 0.08  # m, lowest swing apex of a re-planting step (above the contact height band)


class _Stepping(_BuilderCore):
    """Re-planting steps: shuffle (the primitive), turn, climb."""

    @staticmethod
    def _arm_keys(sides, amp):
        """Arm swing keys: a left footfall brings the right arm forward and the left arm back."""
        kl, kr = [], []
        for s in sides:
            fwd_arm, back_arm = amp, -0.6 * amp
            kl.append(back_arm if s == LEFT else fwd_arm)
            kr.append(fwd_arm if s == LEFT else back_arm)
        return kl, kr

    def shuffle(
        self,
        targets,
        pelvis_xz,
        heading,
        *,
        step_time,
        max_len,
        max_angle,
        clearance,
        first=None,
        lean=0.0,
        arm=0.3,
        weight_shift=0.0,
        step_to=False,
    ):
        """Re-planting steps from the current feet to ``targets`` [(xz, yaw, support)] * 2 (left, right), the
        pelvis ending over them at ``pelvis_xz`` facing ``heading``. Feet alternate, each moving at most
        ``max_len`` and turning the feet apart by at most ``max_angle`` per step; ``step_to`` brings both feet
        onto each intermediate stance instead (stairs). Returns the number of frames emitted."""
        b, rng = self.body, self.rng
        cur = [self.feet[LEFT][-1], self.feet[RIGHT][-1]]
        x0, h0 = np.asarray(self.last["xz"]), float(self.last["yaw"])
        dh = float(_wrap(heading - h0))
        dist = max(float(np.linalg.norm(targets[s][0] - cur[s].xz)) for s in (LEFT, RIGHT))
        turn = max(abs(float(_wrap(targets[s][1] - cur[s].yaw))) for s in (LEFT, RIGHT))
        if dist < 0.015 and turn < 0.03 and np.linalg.norm(pelvis_xz - x0) < 0.015:
            return 0
        # each foot moves two stages per step (one for the first and the closing step)
        n_dist = 1 if dist <= max_len else math.ceil(2 * dist / max_len - 1e-9)
        n = max(1, math.ceil(abs(dh) / max_angle - 1e-9), n_dist)
        if first is None:
            if abs(dh) > 0.2:
                first = LEFT if dh > 0 else RIGHT
            else:
                move = np.asarray(pelvis_xz) - x0
                lat = float(move @ _left(h0))
                if abs(lat) > 0.05:
                    first = LEFT if lat > 0 else RIGHT
                else:
                    first = int(np.argmax([np.linalg.norm(targets[s][0] - cur[s].xz) for s in (LEFT, RIGHT)]))
                    if dist < 0.05:
                        first = int(rng.integers(2))
        widths = [
            float(np.linalg.norm(cur[LEFT].xz - cur[RIGHT].xz)),
            float(np.linalg.norm(targets[LEFT][0] - targets[RIGHT][0])),
        ]
        plan = []  # (side, xz, yaw, support)
        level = max(max(c.support for c in cur), max(t[2] for t in targets))
        accept = None if step_to else (lambda top: top <= level + 0.03)  # re-planting never climbs

        fracs = None
        if step_to:
            fracs = self._stage_fracs(x0, np.asarray(pelvis_xz), max_len)
            n = max(len(fracs), math.ceil(abs(dh) / max_angle - 1e-9))
            if len(fracs) < n:
                fracs = np.linspace(0.0, 1.0, n + 1)[1:]

        def stage(k, side):
            if k == n:
                return targets[side]
            f = fracs[k - 1] if fracs is not None else k / n
            pk = x0 + (np.asarray(pelvis_xz) - x0) * f
            w = widths[0] + (widths[1] - widths[0]) * f
            direction = _unit(np.asarray(pelvis_xz) - x0) if np.linalg.norm(pelvis_xz - x0) > 0.05 else None
            return self._stance(pk, h0 + dh * f, w, direction, accept=accept)[side]

        if step_to:
            # both feet onto every stage (one tread at a time), the leading foot alternating
            for k in range(1, n + 1):
                lead = first if k % 2 == 1 else 1 - first
                plan += [(lead, *stage(k, lead)), (1 - lead, *stage(k, 1 - lead))]
        else:
            for k in range(1, n + 1):
                side = first if k % 2 == 1 else 1 - first
                plan.append((side, *stage(k, side)))
            last_side = plan[-1][0]
            plan.append((1 - last_side, *targets[1 - last_side]))
        # timing
        t = rng.uniform(0.12, 0.25)
        feet_now = list(cur)
        keys_t, keys_xz, keys_h, keys_roll, sides_land, land_t = [0.0], [x0], [h0], [0.0], [], []
        sway_amp = b.pelvis_sway * rng.uniform(0.8, 1.3)
        for side, xz, yaw, sup in plan:
            sw = step_time * rng.uniform(0.9, 1.1)
            before, _ = self._pelvis_over(*feet_now)
            new = _Footprint(xz, yaw, sup, 0)
            after_feet = [new if s == side else feet_now[s] for s in (LEFT, RIGHT)]
            after, h_after = self._pelvis_over(*after_feet)
            # mid-swing: the pelvis shifts towards the stance foot (further when climbing, where the body has
            # to get over the new support before the trailing foot leaves)
            stance = feet_now[1 - side]
            mid = 0.5 * (before + after)
            to_stance = stance.xz + _fwd(stance.yaw) * self.ankle_back - mid
            frac = weight_shift if weight_shift else min(sway_amp / max(float(np.linalg.norm(to_stance)), 1e-6), 0.6)
            keys_t += [t + 0.5 * sw, t + sw]
            keys_xz += [mid + frac * to_stance, after]
            keys_h += [keys_h[-1], h_after]  # the mid-swing key is set below
            keys_roll += [_SIDE_SIGN[1 - side] * b.pelvis_roll_swing * 0.5, 0.0]
            down = sup < feet_now[side].support - 0.05
            self.step(side, xz, yaw, sup, t, t + sw, toe_off=0.0, clearance=0.02 if down else clearance)
            feet_now = after_feet
            sides_land.append(side)
            land_t.append(t + sw)
            t += sw + rng.uniform(0.06, 0.16)
        t_end = t + rng.uniform(0.15, 0.3)
        keys_t.append(t_end)
        keys_xz.append(np.asarray(pelvis_xz))
        keys_h.append(h0 + dh)
        keys_roll.append(0.0)
        nf = self.frames(t_end)
        tt = np.arange(1, nf + 1) / FPS
        kh = np.unwrap(np.asarray(keys_h))
        kh += 2 * np.pi * np.round((h0 - kh[0]) / (2 * np.pi))
        kh[-1] = kh[-2] + _wrap(h0 + dh - kh[-2])
        # mid-swing heading keys: halfway between the neighbours
        for i in range(1, len(kh) - 1, 2):
            kh[i] = 0.5 * (kh[i - 1] + kh[i + 1])
        kl, kr = self._arm_keys(sides_land, arm * b.arm_swing)
        env = _smooth(tt / 0.3) * _smooth((t_end - tt) / 0.3)
        lean_curve = lean * np.sin(np.pi * np.clip(tt / t_end, 0, 1)) ** 2
        self.emit(
            nf,
            xz=_keys(keys_t, keys_xz, tt),
            yaw=_keys(keys_t, kh, tt),
            roll=_keys(keys_t, keys_roll, tt),
            arm_l=_keys([0.0, *land_t, t_end], [0.0, *kl, 0.0], tt) * env,
            arm_r=_keys([0.0, *land_t, t_end], [0.0, *kr, 0.0], tt) * env,
            lean=float(self.last["lean"]) + lean_curve,
            y_rel=np.full(nf, self.stand_h),
        )
        return nf

    def _stage_fracs(self, a, b, max_len):
        """Fractions (0, 1] of the way from ``a`` to ``b`` (pelvis x, z) at which to stand when climbing: the
        middle of every level (stair tread) the line crosses, then more stops wherever two are over
        ``max_len`` apart; the last is 1."""
        d = float(np.linalg.norm(b - a))
        if d < 1e-6:
            return np.ones(1)
        s = np.append(np.arange(0.0, d, 0.02), d)
        pts = a[None, :] + (s / d)[:, None] * (b - a)[None, :]
        h = self.surface(pts[:, 0], pts[:, 1])
        cuts = np.flatnonzero(np.abs(np.diff(h)) > 0.01) + 1
        starts, stops = np.concatenate([[0], cuts]), np.concatenate([cuts, [len(s)]])
        stops_m = [0.0]
        for i0, i1 in list(zip(starts, stops))[1:-1]:  # levels strictly between the start and the end one
            if s[i1 - 1] - s[i0] >= 0.18:  # deep enough to stand on
                stops_m.append(0.5 * (s[i0] + s[i1 - 1]))
        stops_m.append(d)
        out = []
        for lo, hi in itertools.pairwise(stops_m):
            k = max(1, math.ceil((hi - lo) / max_len - 1e-9))
            out += list(lo + (hi - lo) * np.arange(1, k + 1) / k)
        return np.asarray(out) / d

    def turn(self, heading, step_time=None):
        b = self.body
        pel = np.asarray(self.last["xz"])
        level = max(f[-1].support for f in self.feet)
        targets = self._stance(pel, heading, b.stance_width, direction=None, accept=lambda top: top <= level + 0.03)
        return self.shuffle(
            targets,
            pel,
            heading,
            step_time=step_time or b.shuffle_step_time,
            max_len=0.45,
            max_angle=b.turn_step_angle,
            clearance=_MIN_CLEARANCE,
        )

    def climb(self, target_xz, height, heading, up, where):
        b = self.body
        x0 = np.asarray(self.last["xz"])
        tgt = np.asarray(target_xz, np.float64)
        move = tgt - x0
        if heading is None:
            heading = math.atan2(move[0], move[1]) if np.linalg.norm(move) > 0.1 else float(self.last["yaw"])
        h_turn = math.atan2(move[0], move[1]) if np.linalg.norm(move) > 0.1 else heading
        n_turn = 0
        if abs(float(_wrap(h_turn - self.last["yaw"]))) > 0.8:
            n_turn = self.turn(h_turn)
        targets = self._stance(
            tgt, heading, b.stance_width, direction=_unit(move) if np.linalg.norm(move) > 0.05 else None
        )
        got = max(t[2] for t in targets)
        if abs(got - height) > 0.03:
            raise ValueError(
                f"{where}: the surface under the target stance at {tuple(np.round(tgt, 3))} is {got:.3f} m high, "
                f"not the given height {height:.3f} m"
            )
        n = self.shuffle(
            targets,
            tgt,
            heading,
            step_time=b.climb_step_time,
            max_len=0.7,
            max_angle=b.turn_step_angle,
            clearance=_MIN_CLEARANCE + 0.01,
            lean=0.12 if up else 0.04,
            arm=0.4,
            weight_shift=0.45,
            step_to=True,
        )
        return n_turn + n
