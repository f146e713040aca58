"""What every robot backend does with a command before it reaches a simulator or a vendor SDK.

The safety layer fills and clamps every target first, but a backend is the last line: whatever
arrives (a test, a tool, a bug upstream, a hostile stream), nothing non-finite may be passed on.

- A target entry that is NaN means "no new target" (:class:`xrtk.types.RobotCommand`); one that is
  +-inf is garbage. Both keep that joint's previous target; only the garbage is counted.
- A base twist with any non-finite component stops the base (zero twist) and is counted.
"""

from __future__ import annotations

import math

import numpy as np


def keep_previous_where_not_finite(target: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray, bool]:
    """``target`` with its NaN and +-inf entries replaced by ``previous``; and whether any entry was +-inf."""
    target = np.asarray(target, float)
    if math.isfinite(sum(target.tolist())):  # the common case, in a fraction of a microsecond
        return target, False
    bad = ~np.isfinite(target)
    if not bad.any():  # finite, only their sum overflowed
        return target, False
    return np.where(bad, previous, target), bool(np.isinf(target).any())


def finite_twist(twist: np.ndarray | None) -> tuple[np.ndarray, bool]:
    """The base twist to apply: zeros for none, zeros (stop) for a non-finite one; and whether it was rejected."""
    if twist is None:
        return np.zeros(3), False
    twist = np.asarray(twist, float)
    if not np.isfinite(twist).all():
        return np.zeros(3), True
    return twist.copy(), False
