"""Plausibility checks on XR inputs, shared by the control modes (defence in depth).

The XR sources are expected to deliver plausible values (the pico/quest sources apply
:mod:`xrtk.plausibility`, with tighter, configurable limits), but a control mode stays safe whatever
it is given: a value that is not finite, or lies far beyond what a person and a headset can produce,
is refused before it reaches a solver, a filter or a clutch (the mode writes nothing for it, so the
robot holds its previous target) and is counted. The checks run every tick, so they use plain float
arithmetic on the few elements of a pose (a fraction of a microsecond; no numpy reductions, no
floating-point warnings): NaN fails every comparison, so it is refused like infinity.
"""

from __future__ import annotations

import math

import numpy as np

from xrtk.plausibility import AXIS_RANGE, GRIP_RANGE
from xrtk.types import Pose

#: Positions farther than this from their frame's origin (a tracking space, the robot world) are not
#: measurements but corrupt values: a tracking volume is tens of metres across. Metres.
PLAUSIBLE_RANGE_M = 100.0
#: A quaternion whose norm differs from 1 by more than this is corrupt; a nearer one is normalised.
QUATERNION_NORM_TOLERANCE = 0.1
#: An analog input (grip, trigger: 0..1; stick axis: -1..1) beyond its range by more than this is
#: corrupt; within it, the value is clipped into the range.
ANALOG_SLACK = 0.5


def within(a: np.ndarray, bound: float) -> bool:
    """Every element of ``a`` is finite and its Euclidean norm (over all elements) is at most ``bound``."""
    return math.hypot(*a.ravel().tolist()) <= bound  # hypot never overflows; NaN compares False


def finite(a: np.ndarray) -> bool:
    """Every element of ``a`` is finite (and their sum is representable)."""
    return math.isfinite(sum(a.ravel().tolist()))


def unit_quaternion(q: np.ndarray) -> np.ndarray | None:
    """``q`` (x, y, z, w) normalised, or None when it is not (nearly) a unit quaternion."""
    n = math.hypot(*q.tolist())
    if not abs(n - 1.0) <= QUATERNION_NORM_TOLERANCE:
        return None
    return q if abs(n - 1.0) < 1e-9 else q / n  # (nearly) unit already: no copy


def plausible_pose(pose: Pose, bound: float = PLAUSIBLE_RANGE_M) -> tuple[float, ...] | None:
    """``pose`` as 7 floats (x, y, z, qx, qy, qz, qw; the quaternion normalised), or None when its
    position is not finite or farther than ``bound`` from the origin, or its quaternion is not a unit
    quaternion."""
    x, y, z = pose.position.tolist()
    qx, qy, qz, qw = pose.quaternion.tolist()
    if not math.hypot(x, y, z) <= bound:  # NaN compares False
        return None
    n = math.hypot(qx, qy, qz, qw)
    if not abs(n - 1.0) <= QUATERNION_NORM_TOLERANCE:
        return None
    if abs(n - 1.0) >= 1e-9:
        qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    return (x, y, z, qx, qy, qz, qw)


def analog(value: float, bounds: tuple[float, float] = GRIP_RANGE) -> float | None:
    """An analog input (grip, trigger) clipped into ``bounds``, or None when it is not a number or lies
    beyond them by more than :data:`ANALOG_SLACK`."""
    low, high = bounds
    v = float(value)
    if not (low - ANALOG_SLACK <= v <= high + ANALOG_SLACK):
        return None
    return min(max(v, low), high)


def stick(axis: np.ndarray) -> np.ndarray | None:
    """A joystick (x, y), each axis clipped into -1..1, or None when either is corrupt (see :func:`analog`)."""
    a = np.asarray(axis, dtype=float)
    if a.shape != (2,):
        return None
    x, y = analog(a[0], AXIS_RANGE), analog(a[1], AXIS_RANGE)
    return None if x is None or y is None else np.array([x, y])
