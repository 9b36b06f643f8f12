"""Kinematic human-motion synthesiser of the built-in synthetic world (see :mod:`scemos_jax.synth.motion.builder`)."""

from scemos_jax.synth.motion.builder import (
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
    motion_stats,
    synthesize,
)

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
