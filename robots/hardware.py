"""Shared pieces of the hardware adapters: the backend base class, lazy SDK imports, step limits, grippers,
and :class:`ServoStream` (servo targets at a controller's own rate from a thread, between the loop's targets).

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
import logging
import threading
import time
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any, ClassVar

import numpy as np

from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.hookspecs import Plugin
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.robots.models.parts import GRIPPER_STROKE
from xrtk.robots.targets import keep_previous_where_not_finite
from xrtk.types import RobotCommand, RobotDescription

log = logging.getLogger("xrtk.robots.hardware")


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


#: weight of each new interval between the loop's targets in the stream's segment duration
INTERVAL_GAIN = 0.25


class ServoStream:
    """Streams servo set-points at a controller's own rate (``rate_hz``, e.g. 500) from a thread of its own,
    between the targets the control loop gives at its rate.

    Each :meth:`target` starts a straight segment from where the stream is to the new target, covered
    in the loop's interval between targets (``period_s``: one control period at first, then the
    measured intervals smoothed, so a loop paced by the headset's frames streams evenly too; kept
    within one servo slot .. ``timeout_s``); every ``1 / rate_hz`` the thread calls ``send(point)`` with
    the point due on it, each joint moving at most ``max_speed`` (rad/s) from the previous point. It
    never extrapolates: the newest target is the furthest any point goes, and there it stays. The
    stream stops (no ``send``, ``on_stop()`` called once) on :meth:`stop` (a hold) and when no target
    came for ``timeout_s`` (the loop stalled: ``stale_stops``); the next target resumes from where it
    stopped. Idle, the thread waits without waking. An exception in ``send`` or ``on_stop`` ends
    the streaming; :meth:`check` raises it as a DeviceError (the adapter calls it on its next write).

    ``lock`` serialises every call into the SDK: the thread sends under it, and the adapter takes it
    for its own SDK calls (a hold's stop, health). ``clock`` (s) and ``sleep`` are injectable for tests.
    """

    def __init__(
        self,
        name: str,
        send: Callable[[np.ndarray], Any],
        on_stop: Callable[[], Any],
        rate_hz: float,
        period_s: float,
        max_speed: np.ndarray | float,
        timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Any] = time.sleep,
    ):
        self.name, self._send, self._on_stop = name, send, on_stop
        self.dt, self.period_s, self.timeout_s = 1.0 / rate_hz, period_s, timeout_s
        self.max_step = np.asarray(max_speed, float) * self.dt
        self._clock, self._sleep = clock, sleep
        self.lock = threading.Condition()
        self._point: np.ndarray | None = None  # the last point sent (or where a stopped stream stands)
        self._start: np.ndarray | None = None  # the segment: from _start at _arrival to _goal at +period_s
        self._goal: np.ndarray | None = None
        self._arrival = 0.0
        self._streaming = False
        self._closed = False
        self.error: BaseException | None = None
        self.sent = 0
        self.late = 0  # servo slots skipped because the thread woke too late
        self.stale_stops = 0
        self._thread = threading.Thread(target=self._run, name=f"xrtk-servo-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def target(self, q: np.ndarray) -> None:
        """A new target from the loop (finite, already step-limited): stream toward it."""
        q = np.array(q, float)
        with self.lock:
            if self.error is not None or self._closed:
                return
            now = self._clock()
            if self._streaming:  # a steady stream: follow the loop's actual interval between targets
                gap = min(max(now - self._arrival, self.dt), self.timeout_s)
                self.period_s += INTERVAL_GAIN * (gap - self.period_s)
            self._start = q.copy() if self._point is None else self._point.copy()
            if self._point is None:
                self._point = q.copy()
            self._goal, self._arrival = q, now
            self._streaming = True
            self.lock.notify_all()

    def stop(self) -> None:
        """A hold: stop streaming (no ``on_stop``: the caller stops the robot); see :meth:`start_from`."""
        with self.lock:
            self._streaming = False
            self._point = self._start = self._goal = None

    def start_from(self, q: np.ndarray) -> None:
        """Where the robot is (after a hold): the next target's segment starts here. Without it the first
        target after a hold is sent as it is."""
        with self.lock:
            self._streaming = False
            self._point, self._start, self._goal = np.array(q, float), None, None

    def check(self) -> None:
        """Raise the error that ended the streaming, if any (as a DeviceError naming the stream)."""
        if self.error is not None:
            raise DeviceError(f"{self.name}: the servo stream failed: {self.error}") from self.error

    def close(self) -> None:
        with self.lock:
            self._closed = True
            self._streaming = False
            self.lock.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)

    def point_at(self, now: float) -> np.ndarray | None:
        """The next point to send at time ``now`` (under ``lock``; None: nothing to send)."""
        if self._goal is None or self._start is None or self._point is None:
            return None
        frac = (now - self._arrival) / self.period_s
        want = self._goal if frac >= 1.0 else self._start + (self._goal - self._start) * max(frac, 0.0)
        return self._point + np.clip(want - self._point, -self.max_step, self.max_step)

    def step(self, now: float) -> None:
        """One servo slot (under ``lock``): stop when stale, else send the point due at ``now``."""
        if not self._streaming:
            return
        if now - self._arrival > self.timeout_s:
            self._streaming = False
            self.stale_stops += 1
            self._call(self._on_stop)
            return
        point = self.point_at(now)
        if point is None:
            return
        self._point = point
        self._call(self._send, point)
        self.sent += 1

    def _call(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - surfaced by check() on the adapter's next write
            self.error = exc
            self._streaming = False
            log.error("%s: servo stream stopped: %s", self.name, exc)
            if fn is not self._on_stop:
                try:
                    self._on_stop()
                except Exception as stop_exc:  # noqa: BLE001 - the first error is the one reported
                    log.error("%s: stopping after the error failed too: %s", self.name, stop_exc)

    def _run(self) -> None:
        due: float | None = None
        while True:
            with self.lock:
                while not self._closed and not self._streaming and self.error is None:
                    self.lock.wait()  # idle (no target yet, a hold, a stale stop): no wake-ups
                    due = None
                if self._closed or self.error is not None:
                    return
                now = self._clock()
                due = now if due is None else due
                self.step(now)
            due += self.dt
            now = self._clock()
            if now >= due + self.dt:  # woke more than a slot late: skip the missed slots, never bunch
                missed = int((now - due) / self.dt)
                self.late += missed
                due += missed * self.dt
            self._sleep(max(0.0, due - now))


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
