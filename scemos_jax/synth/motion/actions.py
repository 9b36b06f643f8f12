"""What the motion synthesiser is given and what it returns: the actions (:class:`Walk`, :class:`Turn`,
:class:`SitDown`, :class:`StandUp`, :class:`StepUp`, :class:`StepDown`, :class:`Idle`), the synthesised
sequence (:class:`SynthMotion`, one :class:`Segment` per action), the body (:class:`BodyParams`: proportions and
motion style), the surface callback's type and the seated pelvis height."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from scemos_jax.motion import FPS
from scemos_jax.skeleton import REST_OFFSETS
from scemos_jax.synth.motion.kinematics import _FOOT

SurfaceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

# Pelvis height above the seat surface when seated (m); the rooms' sit targets use the same value.
SEAT_PELVIS_OFFSET = 0.10
# Accepted range of (seated pelvis y - seat height) for SitDown (m).
SEAT_PELVIS_RANGE = (0.05, 0.15)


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

# Joints whose offsets BodyParams scales by leg_ratio, torso_ratio and arm_ratio.
_LEG_GROUP = (1, 2, 4, 5, 7, 8)
_TORSO_GROUP = (3, 6, 9, 12, 13, 14, 15)
_ARM_GROUP = (16, 17, 18, 19, 20, 21)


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
