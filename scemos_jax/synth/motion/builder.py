"""Kinematic human-motion synthesiser of the built-in synthetic world.

``synthesize(actions, body, surface_height, rng)`` turns a list of actions into one continuous, physically clean
motion of the 22-joint SMPL-X skeleton (:mod:`scemos_jax.skeleton`) at 20 fps, in the world frame of DESIGN.md
(metres, y up, a body faces local +Z, its left is local +X, heading = yaw of the forward axis about +y)::

    body = BodyParams.sample(rng)                       # proportions (offsets scaled 0.9-1.1) and style
    motion = synthesize([Walk(path), SitDown(seat_xyz, heading, seat_h), Idle(2.0), StandUp(),
                         Walk(path2), StepUp(xz, h), StepDown(xz2, 0.0)], body, surface_height, rng)
    motion.positions, motion.rotations, motion.contacts, motion.offsets, motion.segments

Actions: :class:`Walk`, :class:`Turn`, :class:`SitDown`, :class:`StandUp`, :class:`StepUp`, :class:`StepDown`,
:class:`Idle`; each starts from the previous one's end pose. :func:`motion_stats` gives quality figures
(penetration, foot sliding, FK error) to screen generated sequences. Lying down is not synthesised.

How it works (numpy, vectorised over frames; about 8,000 frames/s on one core):

1. Every action is planned as footprints (flat ankle position, yaw, supporting surface height, planted frame
   range) plus per-frame pelvis and posture channels (pelvis x/z, height, yaw/pitch/roll, spine lean and twist,
   arm swing, hands-on-thighs weight). Walking places footprints along the smoothed path, alternating left and
   right, ``step_width`` apart, with the body's stride and cadence; turns and short repositioning moves are
   small re-planting steps; the seat and step actions re-plant the feet where they must stand.
2. Surfaces come from the ``surface_height(x, z)`` callback only: a foot is planted at the highest surface
   under its sole (heel, ankle, ball and toe points); footprints straddling an edge are slid along the motion
   until the sole is flat. The pelvis height follows the (smoothed) height of the supporting feet.
3. A global pass computes the hips from the pelvis, raises the heel of a planted foot that the straight leg can
   no longer reach (a roll about the ball of the foot, which stays fixed) plus a scripted heel rise before
   toe-off, lowers the pelvis smoothly wherever a planted foot would still be out of reach, and builds each
   swing as an arc between footprints that clears the surfaces on its way (rising first onto a higher surface,
   moving over first before lowering onto a lower one).
4. Analytic two-bone IK (hip-knee-ankle, shoulder-elbow-wrist) gives the limb rotations; the ankle rotation
   holds the foot (ball joint) flat while planted. Positions are the forward kinematics of the returned
   rotations, so they agree to float precision. Foot contacts are :func:`scemos_jax.motion.foot_contacts` of
   those positions against the surface under each foot joint. Feet move either clearly (over 0.35 m/s or above
   the contact height band) or not at all, so the contact frames are the planted ones.

Seated pose: the pelvis sits ``seat_pelvis_xyz[1] - seat_height`` above the seat (the synthetic world's rooms
use :data:`SEAT_PELVIS_OFFSET` = 0.10 m, ``RoomConfig.pelvis_above_seat``); the hip joints are then about 1 cm
above the seat surface, the thighs at seat height, the feet planted on the floor in front and the hands resting
on the thighs.

Clearance: footprints and swing feet reach about 0.15 m to the side of the walking path and the hands about
0.25 m, so paths planned with a body radius of 0.25 m can graze furniture at corners (``motion_stats`` reports
it); 0.35 m keeps them clear.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from scemos_jax import rotations as R
from scemos_jax.motion import FPS, foot_contacts
from scemos_jax.skeleton import (
    ANKLE_HEIGHT,
    FOOT_HEIGHT,
    FOOT_JOINTS,
    JOINT,
    NUM_JOINTS,
    REST_OFFSETS,
    bone_lengths,
    forward_kinematics,
    standing_pelvis_height,
)

SurfaceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

# Pelvis height above the seat surface when seated (m); the rooms' sit targets use the same value.
SEAT_PELVIS_OFFSET = 0.10
# Accepted range of (seated pelvis y - seat height) for SitDown (m).
SEAT_PELVIS_RANGE = (0.05, 0.15)

# Legs are solved to at most REACH of their full length (exact); beyond it the IK distance is softly clamped.
_REACH = 0.99
_REACH_HARD = 0.999
_MAX_HEEL_RISE = 1.0  # rad, largest roll of a planted foot about its ball
_HEEL_RATE = 3.2  # rad/s, slowest heel rise once the heel leaves the ground (the ankle moves > 0.35 m/s)
_MIN_CLEARANCE = 0.08  # m, lowest swing apex of a re-planting step (above the contact height band)
_HEEL_BACK = 0.06  # heel sole point behind the ankle (m, scaled with the legs)
_TOE_AHEAD = 0.05  # toe tip ahead of the ball joint (m, scaled with the legs)
_FLAT_TOL = 0.01  # a footprint whose sole samples differ by more than this straddles an edge (m)
_EDGE_MARGIN = 0.04  # footprints keep heel and toe this far from an edge when they can (m)
_MAX_RISE = 0.45  # m, largest surface height change of one step
_SHARP_CORNER = 1.75  # rad, path corners sharper than this are walked as stop - turn - go
_PATH_SIGMA = 0.15  # m, Gaussian rounding of walking-path corners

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
_LEG_GROUP = (1, 2, 4, 5, 7, 8)
_TORSO_GROUP = (3, 6, 9, 12, 13, 14, 15)
_ARM_GROUP = (16, 17, 18, 19, 20, 21)


# ----------------------------------------------------------------------------------------------------------
# Actions


@dataclasses.dataclass(frozen=True)
class Walk:
    """Walk along ``path_xz`` [K, 2] (world x, z waypoints, collision-free, e.g. from the path planner). The
    pelvis ends standing at the last waypoint, facing the final path direction. A first waypoint away from the
    current pelvis is joined by a straight segment; a start direction more than ~35 degrees off the current
    heading is preceded by a turn on the spot, and a corner sharper than ~100 degrees is walked as stop, turn on
    the spot, go on. Other corners are rounded (Gaussian of 0.15 m): the pelvis passes up to 0.09 m inside a
    90-100 degree corner, the feet step_width / 2 either side of it. A step that changes the surface height by
    more than 0.45 m raises ValueError (the path crosses an obstacle). ``speed`` (m/s) overrides the body's
    walking speed; the stride scales with the square root of the speed ratio."""

    path_xz: np.ndarray
    speed: float | None = None
    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class Turn:
    """Turn on the spot to the absolute ``heading`` (radians) with small re-planting steps."""

    heading: float
    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class SitDown:
    """Sit on a seat: from standing in front of it, step round to face ``heading`` (the seated facing) with the
    feet on the floor in front of the seat, then lower the pelvis onto ``seat_pelvis_xyz`` (world; its y must be
    0.05-0.15 m above ``seat_height``, and the surface there must be ``seat_height`` within 3 cm) while the trunk
    leans forward and back, the hands settling on the thighs. A pelvis more than 0.7 thigh lengths behind the
    seat's front edge (deep sofas) slides forward to that distance, so that the knees pass the edge with the
    feet on the floor. Raises ValueError when the seat is too high for the feet to reach the floor."""

    seat_pelvis_xyz: tuple[float, float, float]
    heading: float
    seat_height: float
    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class StandUp:
    """Stand up from the current seat to the standing spot the matching SitDown started from."""

    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class StepUp:
    """Step onto a platform or stair: the pelvis ends standing above ``target_xz`` with both feet on the surface
    there, whose height must be ``height`` (checked against the surface callback, 3 cm tolerance). The body
    faces the direction of travel unless ``heading`` is given. Slow re-planting steps of at most 0.7 m (lead
    foot up, trailing foot after it; farther targets take more steps), turning on the spot first when the
    target lies more than ~45 degrees off the current heading."""

    target_xz: tuple[float, float]
    height: float
    heading: float | None = None
    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class StepDown:
    """Step off a platform or stair down to the surface at ``target_xz`` of height ``height``; as StepUp."""

    target_xz: tuple[float, float]
    height: float
    heading: float | None = None
    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class Idle:
    """Stay in place for ``seconds``: breathing, small weight shifts and head motion, feet planted (standing)
    or seated (if the body is seated)."""

    seconds: float
    tag: str | None = None


Action = Walk | Turn | SitDown | StandUp | StepUp | StepDown | Idle


@dataclasses.dataclass(frozen=True)
class Segment:
    """The frames ``[start, stop)`` produced by one action, with the action's goal in world units
    (JSON-friendly floats and lists) for text generation, and the action's ``tag``.

    ====================  ======================================================================================
    kind                  target
    ====================  ======================================================================================
    walk                  end_xz (pelvis at the end), heading (final), path_length (of the given path, m)
    turn                  heading
    sit                   seat_pelvis_xyz (given), seated_pelvis_xyz (reached: slid forward on deep seats so the
                          knees pass the front edge), heading, seat_height
    stand_up              seat_pelvis_xyz (where the pelvis sat), seat_height
    step_up / step_down   target_xz, height
    idle / sit_idle       seconds (sit_idle: an Idle while seated)
    ====================  ======================================================================================

    Kinds are the text kinds of :mod:`scemos_jax.synth.texts`.
    """

    kind: str
    start: int
    stop: int
    target: dict
    tag: str | None = None


@dataclasses.dataclass(frozen=True)
class SynthMotion:
    """One synthesised sequence at 20 fps.

    positions: [T, 22, 3] world joint positions (m), float32; equal to
      ``forward_kinematics(quat_to_matrix(rotations), positions[:, 0], offsets)``.
    rotations: [T, 22, 4] unit quaternions (w, x, y, z), joint 0 the global pelvis orientation, the others
      relative to their parent; sign-continuous over time. float32.
    contacts: [T, 4] foot contacts (left ankle, right ankle, left foot, right foot) from
      :func:`scemos_jax.motion.foot_contacts` against ``support`` (float32, 0/1).
    support: [T, 4] surface height under the four foot joints (m).
    offsets: [22, 3] bone offsets used (the body's scaled rest offsets), float32.
    seated: [T] bool, the pelvis rests on a seat.
    segments: one per action, in order, covering all frames.
    """

    positions: np.ndarray
    rotations: np.ndarray
    contacts: np.ndarray
    support: np.ndarray
    offsets: np.ndarray
    seated: np.ndarray
    segments: tuple[Segment, ...]
    fps: int = FPS

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])


# ----------------------------------------------------------------------------------------------------------
# Body


@dataclasses.dataclass(frozen=True)
class BodyParams:
    """Proportions and motion style of one synthetic person (lengths in metres, angles in radians, times in
    seconds). ``BodyParams()`` is the SMPL-X neutral body with average style; ``sample(rng)`` varies both."""

    height_scale: float = 1.0  # uniform scale of the skeleton (1: SMPL-X neutral, about 1.7 m tall)
    leg_ratio: float = 1.0  # extra scale of the leg bones
    torso_ratio: float = 1.0  # extra scale of the spine, neck, head and collar bones
    arm_ratio: float = 1.0  # extra scale of the arm bones
    walk_speed: float = 1.2  # m/s
    step_length: float = 0.62  # distance between successive footprints at walk_speed (m)
    step_width: float = 0.13  # lateral distance between the left and right footprints when walking
    stance_width: float = 0.17  # ... when standing
    duty: float = 0.6  # stance fraction of the gait cycle
    swing_clearance: float = 0.06  # ankle lift of a walking swing over the straight line
    toe_off: float = 0.35  # heel rise before a walking foot leaves the ground
    toe_out: float = 0.05  # outward foot yaw, each side
    arm_swing: float = 0.3  # forward arm swing amplitude while walking
    elbow_bend: float = 0.3  # elbow flexion when the arms hang
    pelvis_bob: float = 0.015  # vertical pelvis oscillation amplitude while walking
    pelvis_sway: float = 0.025  # lateral pelvis sway towards the stance foot
    pelvis_yaw_swing: float = 0.06  # pelvis rotation with the stepping leg
    pelvis_roll_swing: float = 0.035  # pelvis drop on the swing side
    walk_crouch: float = 0.025  # pelvis lowering while walking
    stand_crouch: float = 0.02  # pelvis lowering when standing (knees soft)
    torso_lean: float = 0.06  # forward trunk lean while walking
    pelvis_tilt: float = 0.05  # anterior pelvis tilt when standing
    turn_step_angle: float = 0.6  # largest heading change per re-planting step
    shuffle_step_time: float = 0.4  # swing time of a re-planting step
    climb_step_time: float = 0.55  # swing time of a step up / down
    sit_time: float = 1.5  # pelvis descent onto a seat
    stand_time: float = 1.3  # rise from a seat
    sit_lean: float = 0.65  # peak forward trunk lean while sitting down / standing up
    seated_slouch: float = 0.2  # forward spine lean when seated with the hands on the thighs
    sit_feet_forward: float = 0.42  # ankles ahead of the seated pelvis
    sit_feet_width: float = 0.22  # lateral distance between the feet when seated
    breath_rate: float = 0.25  # breaths per second

    @property
    def cadence(self) -> float:
        """Steps per second at ``walk_speed``."""
        return self.walk_speed / self.step_length

    @classmethod
    def sample(cls, rng: np.random.Generator) -> BodyParams:
        """A random body: height scale 0.9-1.1 (plus +-3 % per limb group), walking speed 0.8-1.5 m/s with a
        matching stride (cadence about 1.5-2.3 steps/s) and varied gait, arm and sitting style."""
        u = rng.uniform
        hs = u(0.9, 1.1)
        leg = u(0.97, 1.03)
        speed = u(0.8, 1.5)
        hip_height = 0.86 * hs * leg
        step = hip_height * (0.48 + 0.2 * speed) * u(0.93, 1.04)
        return cls(
            height_scale=hs,
            leg_ratio=leg,
            torso_ratio=u(0.97, 1.03),
            arm_ratio=u(0.96, 1.04),
            walk_speed=speed,
            step_length=step,
            step_width=u(0.09, 0.16) * hs,
            stance_width=u(0.14, 0.22) * hs,
            duty=0.62 - 0.04 * (speed - 0.8) / 0.7 + u(-0.01, 0.01),
            swing_clearance=u(0.045, 0.08) * hs,
            toe_off=u(0.25, 0.45),
            toe_out=u(0.0, 0.12),
            arm_swing=u(0.15, 0.45) * (0.7 + 0.3 * speed / 1.15),
            elbow_bend=u(0.15, 0.45),
            pelvis_bob=u(0.008, 0.02),
            pelvis_sway=u(0.015, 0.035),
            pelvis_yaw_swing=u(0.03, 0.09),
            pelvis_roll_swing=u(0.02, 0.05),
            walk_crouch=u(0.015, 0.04),
            stand_crouch=u(0.012, 0.03),
            torso_lean=u(0.0, 0.1),
            pelvis_tilt=u(0.0, 0.1),
            turn_step_angle=u(0.45, 0.75),
            shuffle_step_time=u(0.32, 0.48),
            climb_step_time=u(0.45, 0.65),
            sit_time=u(1.1, 1.8),
            stand_time=u(1.0, 1.6),
            sit_lean=u(0.5, 0.8),
            seated_slouch=u(0.14, 0.28),
            sit_feet_forward=u(0.36, 0.46) * hs * leg,
            sit_feet_width=u(0.16, 0.28) * hs,
            breath_rate=u(0.2, 0.33),
        )

    def offsets(self) -> np.ndarray:
        """Bone offsets [22, 3] (m, float64): REST_OFFSETS scaled per limb group. The ankle-to-ball offsets keep
        their height, so a flat foot's ball joint stays FOOT_HEIGHT above the sole for every body."""
        off = REST_OFFSETS.astype(np.float64) * self.height_scale
        off[list(_LEG_GROUP)] *= self.leg_ratio
        off[list(_TORSO_GROUP)] *= self.torso_ratio
        off[list(_ARM_GROUP)] *= self.arm_ratio
        for j in _FOOT:
            off[j, [0, 2]] *= self.leg_ratio
            off[j, 1] = REST_OFFSETS[j, 1]
        return off


# ----------------------------------------------------------------------------------------------------------
# Small numerical helpers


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


# ----------------------------------------------------------------------------------------------------------
# The builder: plans actions into footprints and per-frame channels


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


class _Builder:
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

    # -- primitives ----------------------------------------------------------------------------------------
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

    def idle(self, seconds):
        rng = self.rng
        n = self.frames(seconds)
        tt = np.arange(1, n + 1) / FPS
        dur = n / FPS
        env = _smooth(tt / 0.6) * _smooth((dur - tt) / 0.6)
        # head: smooth random glances
        kt = np.arange(0.0, dur + 1.2, rng.uniform(0.9, 1.6))
        kv = rng.normal(0.0, 0.25, len(kt))
        kv[0] = 0.0
        head = float(self.last["head_yaw"]) * (1 - _smooth(tt / 0.5)) + _keys(kt, kv, tt) * env
        if self.seat is not None:
            self.emit(n, head_yaw=head, seated=np.ones(n))
            return n
        period = rng.uniform(2.5, 5.0)
        amp = rng.uniform(0.008, 0.03)
        phase = rng.uniform(0, 2 * np.pi)
        shift = amp * (np.sin(2 * np.pi * tt / period + phase) - np.sin(phase)) * env
        h = float(self.last["yaw"])
        self.emit(
            n,
            xz=np.asarray(self.last["xz"]) + _left(h) * shift[:, None],
            roll=float(self.last["roll"]) + shift,
            bend=float(self.last["bend"]) - shift,
            head_yaw=head,
        )
        return n

    # -- the global pass -----------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------------------
# Public entry point


def _finite(where, n=None, **values):
    """Raises ValueError unless every value is a finite number; the first one must hold ``n`` numbers."""
    for i, (k, v) in enumerate(values.items()):
        want = n if i == 0 else None
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        shape_ok = arr is not None and (arr.shape == (want,) if want else arr.shape == ())
        if not shape_ok or not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: {k} must be {want or 1} finite number(s), got {v!r}")


def _validate(actions, start):
    if not actions:
        raise ValueError("synthesize: the action list is empty")
    for i, a in enumerate(actions):
        where = f"actions[{i}] ({type(a).__name__})"
        if isinstance(a, Walk):
            p = np.asarray(a.path_xz, np.float64)
            if p.ndim != 2 or p.shape[1] != 2 or len(p) < 1 or not np.all(np.isfinite(p)):
                raise ValueError(f"{where}: path_xz must be a finite [K, 2] array, got shape {p.shape}")
            if a.speed is not None and not 0.3 <= a.speed <= 1.8:
                raise ValueError(f"{where}: speed {a.speed} m/s is outside 0.3-1.8")
        elif isinstance(a, Idle):
            if not (math.isfinite(a.seconds) and a.seconds > 0):
                raise ValueError(f"{where}: seconds must be positive, got {a.seconds}")
        elif isinstance(a, Turn):
            _finite(where, heading=a.heading)
        elif isinstance(a, SitDown):
            _finite(where, seat_pelvis_xyz=a.seat_pelvis_xyz, heading=a.heading, seat_height=a.seat_height, n=3)
        elif isinstance(a, (StepUp, StepDown)):
            _finite(where, target_xz=a.target_xz, height=a.height, n=2)
            if a.heading is not None:
                _finite(where, heading=a.heading)
        elif not isinstance(a, StandUp):
            raise ValueError(f"{where}: unknown action type")
    if start is None and not isinstance(actions[0], Walk):
        raise ValueError("synthesize: start=(x, z, heading) is required when the first action is not a Walk")


def synthesize(
    actions: Sequence[Action],
    body: BodyParams,
    surface_height: SurfaceFn,
    rng: np.random.Generator,
    *,
    start: tuple[float, float, float] | None = None,
) -> SynthMotion:
    """Synthesises one continuous motion from ``actions``, each starting from the previous one's end pose.

    Args:
      actions: Walk / Turn / SitDown / StandUp / StepUp / StepDown / Idle, in order.
      body: proportions and style (``BodyParams.sample(rng)`` for a random person).
      surface_height: ``f(x, z) -> y`` top-surface height (world metres) at world points (1-D float arrays of
        equal length in, same-length array out); floors are 0, seats / platforms / steps higher.
      rng: all randomness (timing, speed jitter, idle motion) comes from it; the same state gives identical
        arrays.
      start: standing start pose (pelvis x, z, heading); default: the first Walk's first waypoint, facing
        along its path.
    Returns:
      :class:`SynthMotion` (20 fps, world frame).
    Raises:
      ValueError naming the action when it cannot be performed (sitting while seated, a seat too high, a
      step target whose surface height differs from the given height, ...).
    """
    _validate(actions, start)
    if start is None:
        p = np.asarray(actions[0].path_xz, np.float64)
        h0 = 0.0
        if _polyline_length(p) > 1e-6:  # face along the start of the path
            ss, dense, _ = _smooth_path(p, _PATH_SIGMA)
            i = int(np.searchsorted(ss, min(0.4, ss[-1] / 2)))
            h0 = math.atan2(dense[i, 0] - dense[0, 0], dense[i, 1] - dense[0, 1])
        start = (float(p[0, 0]), float(p[0, 1]), h0)
    bld = _Builder(body, surface_height, rng, start)
    for i, a in enumerate(actions):
        where = f"actions[{i}] ({type(a).__name__})"
        first = bld.t + 1 if i > 0 else 0
        if isinstance(a, StandUp):
            if bld.seat is None:
                raise ValueError(f"{where}: the body is not seated")
        elif not isinstance(a, Idle) and bld.seat is not None:
            raise ValueError(f"{where}: the body is seated; add StandUp() first")
        try:
            _run_action(bld, a, i, where, first)
        except _PlanError as e:
            raise ValueError(f"{where}: {e}") from None
    return bld.solve()


def _run_action(bld: _Builder, a, i: int, where: str, first: int) -> None:
    if isinstance(a, Walk):
        if bld.walk(a.path_xz, a.speed) == 0:  # already there
            bld.idle(0.3)
        end = np.asarray(bld.last["xz"])
        bld.segment(
            "walk",
            first,
            {"end_xz": end.tolist(), "heading": float(bld.last["yaw"]), "path_length": _polyline_length(a.path_xz)},
            a.tag,
        )
    elif isinstance(a, Turn):
        n = bld.turn(float(a.heading))
        if n == 0:
            bld.idle(0.3)
        bld.segment("turn", first, {"heading": float(a.heading)}, a.tag)
    elif isinstance(a, SitDown):
        bld.sit_down(a, where)
        seated = [float(bld.seat["xz"][0]), bld.seat["y"], float(bld.seat["xz"][1])]
        target = {
            "seat_pelvis_xyz": [float(v) for v in a.seat_pelvis_xyz],
            "seated_pelvis_xyz": seated,
            "heading": float(a.heading),
            "seat_height": float(a.seat_height),
        }
        bld.segment("sit", first, target, a.tag)
    elif isinstance(a, StandUp):
        seat = bld.seat
        bld.stand_up()
        bld.segment(
            "stand_up",
            first,
            {
                "seat_pelvis_xyz": [float(seat["xz"][0]), seat["y"], float(seat["xz"][1])],
                "seat_height": seat["seat_height"],
            },
            a.tag,
        )
    elif isinstance(a, (StepUp, StepDown)):
        up = isinstance(a, StepUp)
        n = bld.climb(a.target_xz, float(a.height), a.heading, up, where)
        if n == 0:
            bld.idle(0.3)
        bld.segment(
            "step_up" if up else "step_down",
            first,
            {"target_xz": [float(v) for v in a.target_xz], "height": float(a.height)},
            a.tag,
        )
    elif isinstance(a, Idle):
        seated = bld.seat is not None
        bld.idle(float(a.seconds))
        bld.segment("sit_idle" if seated else "idle", first, {"seconds": float(a.seconds)}, a.tag)


def motion_stats(motion: SynthMotion, surface_height: SurfaceFn, *, max_support: float = 1.5) -> dict[str, float]:
    """Quality figures of a synthesised sequence, to screen generated data (e.g. for paths that pass too close
    to furniture):

    - ``fk_error``: largest |FK(rotations, offsets) - positions| (m);
    - ``penetration``: deepest joint below the surface under it (m; negative: every joint is above it), surfaces
      higher than ``max_support`` (walls) ignored;
    - ``contact_speed``: mean speed (m/s) of the foot joints over the frames flagged in contact;
    - ``max_step``: largest joint displacement between consecutive frames (m);
    - ``bone_drift``: largest change of a bone length over the sequence (m).
    """
    pos = motion.positions.astype(np.float64)
    fk, _ = forward_kinematics(R.quat_to_matrix(motion.rotations.astype(np.float64)), pos[:, 0], motion.offsets)
    x, z = pos[..., 0], pos[..., 2]
    top = np.asarray(surface_height(x.reshape(-1), z.reshape(-1)), np.float64).reshape(x.shape)
    top = np.where(top > max_support, -np.inf, top)
    feet = pos[:, list(FOOT_JOINTS)]
    disp = np.concatenate([feet[1:2] - feet[:1], np.diff(feet, axis=0)], axis=0)
    speed = np.linalg.norm(disp, axis=-1) * motion.fps
    on = motion.contacts > 0.5
    bl = bone_lengths(pos)
    return {
        "fk_error": float(np.abs(fk - pos).max()),
        "penetration": float((top - pos[..., 1]).max()),
        "contact_speed": float(speed[on].mean()) if on.any() else 0.0,
        "max_step": float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).max()) if len(pos) > 1 else 0.0,
        "bone_drift": float(np.abs(bl - bl[:1]).max()),
    }


def _polyline_length(p) -> float:
    p = np.asarray(p, np.float64)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0
