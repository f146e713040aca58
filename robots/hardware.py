"""Shared pieces of the hardware adapters: lazy SDK imports and per-tick step limits.

Adapters import their vendor SDK only inside ``connect()`` through :func:`require`, so
``xrtk list-plugins`` and pipeline validation work on a machine without the SDK.
"""

from __future__ import annotations

import importlib
from types import ModuleType

import numpy as np
from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.robots.targets import keep_previous_where_not_finite


def require(module: str, extra: str | None, what: str) -> ModuleType:
    """``import module`` or raise :class:`MissingDependencyError` naming ``pip install "xrtk[extra]"``."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if exc.name and exc.name != module and not module.startswith(exc.name + "."):
            raise  # the SDK is there but one of *its* imports failed: show the real error
        raise MissingDependencyError(module, extra, what) from None


class StepLimiter:
    """Clamps each new target to ``max_speed * dt`` from the previous one (a last line under the safety layer).

    A NaN or +-inf entry keeps that joint's previous target (:mod:`xrtk.robots.targets`), so nothing
    non-finite reaches the SDK. ``clamps`` counts the ticks on which it had to clamp, ``non_finite``
    the targets with a +-inf entry.
    """

    def __init__(self, max_speed: np.ndarray | float, dt: float):
        self.max_step = np.asarray(max_speed, float) * dt
        self.previous: np.ndarray | None = None
        self.clamps = 0
        self.non_finite = 0

    def reset(self, position: np.ndarray) -> None:
        self.previous = np.asarray(position, float).copy()

    def __call__(self, target: np.ndarray) -> np.ndarray:
        target = np.asarray(target, float)
        if self.previous is None:
            if not np.isfinite(target).all():
                raise DeviceError("a non-finite target before any position is known: nothing to hold")
            self.previous = target.copy()
            return target.copy()
        target, rejected = keep_previous_where_not_finite(target, self.previous)
        self.non_finite += rejected
        out = self.previous + np.clip(target - self.previous, -self.max_step, self.max_step)
        if not np.allclose(out, target, rtol=0, atol=1e-12):
            self.clamps += 1
        self.previous = out.copy()
        return out
