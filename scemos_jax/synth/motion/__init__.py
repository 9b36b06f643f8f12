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

Modules, in the order of the steps above:

- :mod:`~scemos_jax.synth.motion.actions`: the actions, the result (:class:`SynthMotion`, :class:`Segment`) and
  the body (:class:`BodyParams`);
- :mod:`~scemos_jax.synth.motion.kinematics`: limb joint indices, small numerical helpers (easing, monotone
  keyframes, axis rotations) and the analytic two-bone IK;
- :mod:`~scemos_jax.synth.motion.core`: the builder's state, surface queries and foot placement (step 2), the
  per-frame channels and the step schedule;
- :mod:`~scemos_jax.synth.motion.stepping`, :mod:`~scemos_jax.synth.motion.locomotion`,
  :mod:`~scemos_jax.synth.motion.sitting`, :mod:`~scemos_jax.synth.motion.idle`: planning each action (step 1):
  re-planting steps (turns, short moves, stepping up and down), walking along a path, sitting down and
  standing up, idling;
- :mod:`~scemos_jax.synth.motion.solve`: the global pass (steps 3 and 4): pelvis height, heel roll, swings,
  IK, forward kinematics and contacts;
- :mod:`~scemos_jax.synth.motion.builder`: :func:`synthesize`, which validates the actions and runs them on
  the builder; :mod:`~scemos_jax.synth.motion.stats`: :func:`motion_stats`.

Names with a leading underscore are internal to this package and shared among its modules.
"""

from scemos_jax.synth.motion.actions import (
    SEAT_PELVIS_OFFSET,
    SEAT_PELVIS_RANGE,
    Action,
    BodyParams,
    Idle,
    Segment,
    SitDown,
    StandUp,
    StepDown,
    StepUp,
    SurfaceFn,
    SynthMotion,
    Turn,
    Walk,
)
from scemos_jax.synth.motion.builder import synthesize
from scemos_jax.synth.motion.stats import motion_stats

__all__ = [
    "SEAT_PELVIS_OFFSET",
    "SEAT_PELVIS_RANGE",
    "Action",
    "BodyParams",
    "Idle",
    "Segment",
    "SitDown",
    "StandUp",
    "StepDown",
    "StepUp",
    "SurfaceFn",
    "SynthMotion",
    "Turn",
    "Walk",
    "motion_stats",
    "synthesize",
]
