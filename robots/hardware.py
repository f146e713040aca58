"""Shared pieces of the hardware adapters: the backend base class, lazy SDK imports, step limits, grippers.

Every adapter is a :class:`HardwareBackend`: the base imports the vendor SDK only inside
``connect()`` (through :func:`require`, so ``xrtk list-plugins`` and pipeline validation work on a
machine without it), closes again whatever was opened when connecting fails, passes every target
through the adapter's own :class:`StepLimiter`, resumes from the measured joints after a hold, and
answers ``call connect() first`` before a connection. An adapter only says what is specific to it.
"""

from __future__ import annotations

import abc
import contextlib
import importlib
from collections.abc import Iterator
from types import ModuleType
from typing import Any, ClassVar

import numpy as np

from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.hookspecs import Plugin
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.robots.models.parts import GRIPPER_STROKE
from xrtk.robots.targets import keep_previous_where_not_finite
from xrtk.types import RobotCommand, RobotDescription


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


class GripperScale:
    """The description's gripper joint (m: 0 open .. ``GRIPPER_STROKE`` closed) <-> a vendor's gripper units.

    ``open`` and ``closed`` are the vendor values of the two ends; the map is linear and clipped to them.
    """

    def __init__(self, open_value: float, closed_value: float):
        self.open, self.closed = float(open_value), float(closed_value)

    def to_vendor(self, q: float) -> float:
        return self.open + float(np.clip(q / GRIPPER_STROKE, 0.0, 1.0)) * (self.closed - self.open)

    def to_joint(self, value: float) -> float:
        span = self.closed - self.open
        return float(np.clip((value - self.open) / span, 0.0, 1.0)) * GRIPPER_STROKE if span else 0.0


class HardwareBackend(RobotBackend):
    """The life of a hardware adapter; a subclass says what is specific to its robot.

    Class attributes: ``plugin`` (the ``type:`` name, which starts every message), ``sdk`` (the
    vendor modules ``connect()`` imports, in order) and ``extra`` (the pip extra installing them).
    A subclass implements :meth:`_open` (given the imported modules; wrap SDK calls in
    :meth:`_attempt` to say what failed), :meth:`_send` (one limited target), :meth:`_hold`,
    :meth:`_release` (safe on a partial connection), :meth:`read` and :meth:`_counters`.

    The base guarantees: the SDK is imported only in ``connect()``; when ``_open`` fails, everything
    it opened is released and the error is a :class:`DeviceError` naming the backend; every target
    passes the :class:`StepLimiter` (``max_speed`` per joint, ``inf`` = not limited here); after a
    hold the next write starts from the measured joints; ``write`` before ``connect`` is an error,
    ``hold`` before it does nothing; ``non_finite_commands`` counts the commands with a +-inf target
    or a rejected base twist.
    """

    plugin: ClassVar[str]
    sdk: ClassVar[tuple[str, ...]]
    extra: ClassVar[str]

    def __init__(
        self, settings: Any, ctx: BuildContext | None, description: RobotDescription, max_speed: np.ndarray
    ):
        self.settings = settings
        self.rate_hz = ctx.rate_hz if ctx is not None else 90.0
        self._desc = description
        self.limiter = StepLimiter(max_speed, 1.0 / self.rate_hz)
        self.connected = False
        self.holding = True  # until the first write: that one starts from the measured joints
        self.non_finite_commands = 0

    @classmethod
    def record(cls, settings: type, summary: str) -> Plugin:
        """The registration record of this backend (its requirements are the class's ``sdk``, ``extra``)."""
        return Plugin(cls.plugin, cls, settings, summary, requires=cls.sdk, extra=cls.extra)

    @property
    def description(self) -> RobotDescription:
        return self._desc

    # -- the life cycle ----------------------------------------------------------------------------
    def connect(self) -> None:
        modules = [require(m, self.extra, f"the {self.plugin} robot backend") for m in self.sdk]
        try:
            with self._attempt("cannot connect"):
                self._open(*modules)
        except BaseException:
            self.close()
            raise
        self.connected = True
        self.holding = True

    def write(self, command: RobotCommand) -> None:
        self._require()
        if command.hold:
            self.hold()
            return
        if self.holding:  # resume from where the robot is, not from where it was told to be
            self.limiter.reset(self.read().position)
            self.holding = False
        rejected_before = self.limiter.non_finite
        bad_twist = self._send(self.limiter(command.position), command)
        self.non_finite_commands += bool(bad_twist) or self.limiter.non_finite > rejected_before

    def hold(self) -> None:
        if self.connected:
            self.holding = True
            self._hold()

    def close(self) -> None:
        try:
            self._release()
        finally:
            self.connected = False

    def health(self) -> dict[str, Any]:
        return {
            **self._counters(),
            "step_clamps": self.limiter.clamps,
            "non_finite_commands": self.non_finite_commands,
        }

    # -- helpers for subclasses --------------------------------------------------------------------
    def _require(self) -> None:
        if not self.connected:
            raise DeviceError(f"{self.plugin}: call connect() first")

    @contextlib.contextmanager
    def _attempt(self, what: str) -> Iterator[None]:
        """Turn an SDK's exception into ``DeviceError("<plugin>: <what>: <exc>")`` (a DeviceError passes as it is)."""
        try:
            yield
        except DeviceError:
            raise
        except Exception as exc:
            raise DeviceError(f"{self.plugin}: {what}: {exc}") from exc

    # -- what a subclass says ----------------------------------------------------------------------
    @abc.abstractmethod
    def _open(self, *sdk: ModuleType) -> None:
        """Open the robot with the imported ``sdk`` modules (raise DeviceError, or let _attempt name it)."""

    @abc.abstractmethod
    def _send(self, target: np.ndarray, command: RobotCommand) -> bool:
        """Send ``target`` (finite, step-limited, over ``joint_names``); True when ``command``'s base twist
        was rejected as non-finite."""

    @abc.abstractmethod
    def _hold(self) -> None:
        """Stop and hold the measured position (connected)."""

    @abc.abstractmethod
    def _release(self) -> None:
        """Leave the robot holding and release what ``_open`` opened; safe on a partial or no connection."""

    def _counters(self) -> dict[str, Any]:
        """The backend's own counters for ``health()``."""
        return {}
