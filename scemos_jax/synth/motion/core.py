"""The motion builder's base: the state shared by every step of the synthesiser.

:class:`_BuilderCore` holds the body, its bone offsets and the per-frame channels planned so far (pelvis x/z,
height, yaw/pitch/roll, spine lean and twist, arm swing, hands-on-thighs weight, seated), the footprints of each
foot and the segments; it queries the ``surface_height`` callback, places feet (a footprint slides along the
motion until its sole is flat and away from edges), appends channel frames (:meth:`~_BuilderCore.emit`) and
schedules steps. The action mixins (stepping, locomotion, sitting, idle) and the global pass (solve) build on it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from scemos_jax.motion import FPS
from scemos_jax.skeleton import standing_pelvis_height
from scemos_jax.synth.motion.actions import BodyParams, Segment, SurfaceFn
from scemos_jax.synth.motion.kinematics import _ANKLE, _FOOT, _HIP, _KNEE, _SIDE_SIGN, LEFT, RIGHT, _fwd, _left

_HEEL_BACK = 0.06  # heel sole point behind the ankle (m, scaled with the legs)
_TOE_AHEAD = 0.05  # toe tip ahead of the ball joint (m, scaled with the legs)
_FLAT_TOL = 0.01  # a footprint whose sole samples differ by more than this straddles an edge (m)
_EDGE_MARGIN = 0.04  # footprints keep heel and toe this far from an edge when they can (m)
_MAX_RISE = 0.45  # m, largest surface height change of one step


class _PlanError(ValueError):
    """A step that cannot be taken; synthesize() re-raises it naming the action."""


@dataclasses.dataclass
class _Footprint:
    xz: np.ndarray  # flat ankle position (x, z)
    yaw: float
    support: float  # surface height under the sole
    land: int  # first planted frame
    lift: int | None = None  # last planted frame (None: planted to the end)
    toe_off: float = 0.0  # scripted heel rise before the lift (rad)
    clearance: float = 0.05  # swing lift into this footprint


# name -> width (1 = scalar per frame)
_CHANNELS = {
    "xz": 2, "y_rel": 1, "y_abs": 1, "m_abs": 1, "yaw": 1, "pitch": 1, "roll": 1, "lean": 1, "twist": 1,
    "bend": 1, "head_yaw": 1, "arm_l": 1, "arm_r": 1, "hands": 1, "seated": 1,
}  # fmt: skip


class _BuilderCore:
    """State, surface queries, foot placement, channel emission and step scheduling of the builder."""

    def __init__(self, body: BodyParams, surface: SurfaceFn, rng: np.random.Generator, start):
        self.body, self.rng, self._surface_fn = body, rng, surface
        self.off = body.offsets()
        self.leg_len = float(np.linalg.norm(self.off[_KNEE[0]]) + np.linalg.norm(self.off[_ANKLE[0]]))
        self.leg_scale = body.height_scale * body.leg_ratio
        self.stand_h = standing_pelvis_height(self.off) - body.stand_crouch
        # ankles stand this far behind the pelvis (rest pose)
        self.ankle_back = -float(self.off[_HIP[0], 2] + self.off[_KNEE[0], 2] + self.off[_ANKLE[0], 2])
        self.t = 0
        self.seat: dict | None = None
        self.segments: list[Segment] = []
        x0, z0, h0 = (float(v) for v in start)
        pel = np.array([x0, z0])
        feet = self._stance(pel, h0, body.stance_width, direction=None)
        self.feet = [[_Footprint(f[0], f[1], f[2], land=0)] for f in feet]
        self.last = {k: np.zeros(w) if w > 1 else 0.0 for k, w in _CHANNELS.items()}
        self.last.update(xz=pel, yaw=h0, y_rel=self.stand_h, pitch=body.pelvis_tilt)
        self.ch = {k: [np.asarray(v, np.float64).reshape(1, -1)] for k, v in self.last.items()}

    # -- surface -------------------------------------------------------------------------------------------
    def surface(self, x, z):
        x = np.asarray(x, np.float64)
        h = np.asarray(self._surface_fn(x.reshape(-1), np.asarray(z, np.float64).reshape(-1)), np.float64)
        if h.size != x.size or not np.all(np.isfinite(h)):
            raise ValueError(
                f"surface_height must return one finite height per point; got shape {h.shape} for {x.size} points"
            )
        return h.reshape(x.shape)

    def _sole_points(self, side, xz, yaw):
        """Heel, ankle, ball and toe (x, z) of flat footprints, then the heel and toe moved _EDGE_MARGIN out:
        [..., 6, 2]."""
        c = self.off[_FOOT[side]]
        fwd, left = _fwd(yaw), _left(yaw)
        heel, toe, mg = -_HEEL_BACK * self.leg_scale, c[2] + _TOE_AHEAD * self.leg_scale, _EDGE_MARGIN
        along = np.array([heel, 0.0, c[2], toe, heel - mg, toe + mg])
        lat = np.array([0.0, 0.0, c[0], c[0], 0.0, c[0]])
        return xz[..., None, :] + along[:, None] * fwd[..., None, :] + lat[:, None] * left[..., None, :]

    def _settle(self, side, xz, yaw, direction, only_forward=False, accept=None):
        """Slide a footprint by up to 0.25 m along ``direction`` (unit x, z; None: along the foot, then
        sideways by up to 0.1 m) until its sole is flat, away from edges, and ``accept(support)`` holds; the
        nearest such spot wins. Returns (xz, support = highest surface under the sole)."""
        k = np.arange(1, 11) * 0.025
        if direction is None:
            fwd, left = _fwd(yaw), _left(yaw)
            steps = [
                np.zeros((1, 2)),
                np.stack([-k, k], 1).reshape(-1, 1) * fwd,
                np.stack([-k[:4], k[:4]], 1).reshape(-1, 1) * left,
            ]
            cand = xz[None, :] + np.concatenate(steps, 0)
        else:
            shifts = (
                np.concatenate([[0.0], k]) if only_forward else np.concatenate([[0.0], np.stack([-k, k], 1).ravel()])
            )
            cand = xz[None, :] + shifts[:, None] * direction[None, :]
        pts = self._sole_points(side, cand, np.full(len(cand), yaw))
        hts = self.surface(pts[..., 0], pts[..., 1])
        top = hts[:, :4].max(axis=1)
        ok = hts.max(axis=1) - hts.min(axis=1) <= _FLAT_TOL
        if accept is not None:
            ok &= accept(top)
        i = int(np.argmax(ok)) if ok.any() else 0
        return cand[i], float(top[i])

    def _stance(self, pelvis_xz, heading, width, direction, accept=None, only_forward=False):
        """Both feet of a standing pose with the pelvis over ``pelvis_xz``: [(xz, yaw, support)] * 2."""
        out = []
        for side in (LEFT, RIGHT):
            s = _SIDE_SIGN[side]
            xz = pelvis_xz - _fwd(heading) * self.ankle_back + _left(heading) * (s * width / 2)
            yaw = heading + s * self.body.toe_out
            xz, sup = self._settle(side, xz, yaw, direction, only_forward=only_forward, accept=accept)
            out.append((xz, yaw, sup))
        return out

    def _pelvis_over(self, fl, fr):
        """Standing pelvis (x, z) and heading over two footprints."""
        h = math.atan2(math.sin(fl.yaw) + math.sin(fr.yaw), math.cos(fl.yaw) + math.cos(fr.yaw))
        return (fl.xz + fr.xz) / 2 + _fwd(h) * self.ankle_back, h

    def support_level(self):
        """Mean support height of the feet currently planted."""
        return 0.5 * (self.feet[LEFT][-1].support + self.feet[RIGHT][-1].support)

    # -- emitting ------------------------------------------------------------------------------------------
    def frames(self, seconds):
        return max(1, round(seconds * FPS))

    def emit(self, n, **vals):
        for k in _CHANNELS:
            if k in vals:
                v = np.asarray(vals[k], np.float64).reshape(n, -1)
            else:
                v = np.repeat(np.asarray(self.last[k], np.float64).reshape(1, -1), n, axis=0)
            self.ch[k].append(v)
            self.last[k] = v[-1].copy() if v.shape[1] > 1 else float(v[-1, 0])
        self.t += n

    def step(self, side, xz, yaw, support, lift_s, land_s, toe_off=0.0, clearance=0.05):
        """Schedules a step of foot ``side`` (times in seconds from the current frame)."""
        cur = self.feet[side][-1]
        if abs(support - cur.support) > _MAX_RISE:
            raise _PlanError(
                f"a step from ({cur.xz[0]:.2f}, {cur.xz[1]:.2f}) to ({xz[0]:.2f}, {xz[1]:.2f}) changes the surface "
                f"height by {support - cur.support:+.2f} m (more than {_MAX_RISE} m): the path crosses an obstacle"
            )
        lift = max(self.t + round(lift_s * FPS), cur.land)
        land = max(self.t + round(land_s * FPS), lift + 3)
        cur.lift, cur.toe_off = lift, toe_off
        self.feet[side].append(
            _Footprint(np.asarray(xz, np.float64), float(yaw), float(support), land, toe_off=0.0, clearance=clearance)
        )
        return land

    def segment(self, kind, start, target, tag):
        self.segments.append(Segment(kind, start, self.t + 1, target, tag))
