"""The motion builder and the synthesiser's entry point :func:`synthesize`: validates the actions, runs each on
one :class:`_Builder` (the action mixins on the builder's core) and solves the result."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from scemos_jax.synth.motion.actions import (
    Action,
    BodyParams,
    Idle,
    SitDown,
    StandUp,
    StepDown,
    StepUp,
    SurfaceFn,
    SynthMotion,
    Turn,
    Walk,
)
from scemos_jax.synth.motion.core import _PlanError
from scemos_jax.synth.motion.idle import _Idle
from scemos_jax.synth.motion.locomotion import _PATH_SIGMA, _Locomotion, _smooth_path
from scemos_jax.synth.motion.sitting import _Sitting
from scemos_jax.synth.motion.solve import _Solver


class _Builder(_Locomotion, _Sitting, _Idle, _Solver):
    """Plans actions into footprints and per-frame channels (one method per action), then :meth:`solve` turns
    them into a :class:`SynthMotion`."""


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


def _polyline_length(p) -> float:
    p = np.asarray(p, np.float64)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0
