"""The interfaces every plugin implements. Small on purpose; units are in the docstrings.

Every concrete class is constructed as ``cls(settings, ctx)``: ``settings`` is an instance of the
plugin's settings dataclass (already validated), ``ctx`` the :class:`BuildContext`. Construction
must not touch hardware; ``connect()`` does. The loop calls plain methods at control rate.

Lifetime of what a tick hands out (one tick: XR gate -> robot read -> modes -> safety -> write ->
recorder):

* the **frame** (:class:`XRFrame`) is the source's object: ``latest()`` returns the same one to
  every tick until a newer message arrives, and its arrays are read-only (sources freeze them).
  Nobody writes into it, so it may be kept as it is; a control mode computes into its own arrays.
* the **tick input** (:class:`xrtk.operator.TickInput`, with the button events) is immutable.
* the **state** (:class:`RobotState`) is new on every ``RobotBackend.read()`` and the backend never
  touches it again; modes read it and must not write into it; the recorder may keep it.
* the **command** (:class:`RobotCommand`) is the loop's one reused object: modes write their
  joints into it during ``update`` only, and it is cleared at the next tick. What the recorder gets
  (:attr:`RecordSample.command`) is a read-only copy, its own to keep.
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from xrtk.buttons import Button, ButtonClaim
from xrtk.frames import FrameMapping
from xrtk.types import RobotCommand, RobotDescription, RobotState, XRFrame

if TYPE_CHECKING:
    from xrtk.pipeline import PipelineSpec
    from xrtk.video import VideoHub


@dataclass
class BuildContext:
    """What a plugin may know about the pipeline it is built into.

    ``robot`` is the robot backend instance (built first, not yet connected) and ``description``
    its :class:`RobotDescription`; ``pipeline_dir`` resolves relative paths in settings;
    ``rate_hz`` is the control rate; ``video`` gives access to the latest frame of each video source;
    ``spec`` is the validated pipeline (a plugin reads a top-level section of its own from it: ``zenoh:``).
    """

    pipeline_dir: Path = field(default_factory=Path.cwd)
    rate_hz: float = 90.0
    mapping: FrameMapping = field(default_factory=FrameMapping)
    robot: RobotBackend | None = None
    description: RobotDescription | None = None
    video: VideoHub | None = None
    task: str = ""
    spec: PipelineSpec | None = None
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("xrtk"))

    def resolve(self, path: str | Path) -> Path:
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self.pipeline_dir / p)


class Device(abc.ABC):
    """A stateful thing with a lifetime: ``connect()`` then ``close()``; usable as a context manager.

    ``close()`` must be safe to call twice and after a failed ``connect()``.
    """

    def connect(self) -> None:
        """Open the hardware or service. Raise DeviceError with a clear message on failure."""

    def close(self) -> None:
        """Release everything. Idempotent."""

    def health(self) -> dict[str, Any]:
        """Counters and state for the run summary and monitors (JSON-serialisable)."""
        return {}

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class XRSource(Device):
    """Delivers the newest XRFrame without ever blocking the loop.

    ``live`` is True for a source fed by a person with a headset, who may not be there yet: when no
    frame arrives before the loop starts (``loop.start_timeout_s``), the loop starts anyway and the
    robot holds. A source that must stream at once (synthetic, replay) sets it False: no frame in
    time is an error.
    """

    live: bool = True
    #: True when :meth:`wait_frame` returns as soon as a new frame is published (a source whose
    #: thread receives frames and signals them); the loop's ``sync: auto`` synchronises to a live
    #: source only when it does
    signals_frames: bool = False

    @abc.abstractmethod
    def latest(self) -> XRFrame | None:
        """The newest frame received so far (None before the first one). Never blocks.

        The frame's ``recv_ns`` is ``time.monotonic_ns()`` when the message arrived (the loop's
        operator gate computes the frame's age from it on the same clock). The same object is
        returned until a newer frame arrives; it is never modified after it was first returned and
        its arrays are read-only. Return None (or the last frame, which then ages) when the headset
        is gone: the gate holds the robot either way.
        """

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        """The newest frame once it is not ``after`` (the frame the last tick used), waiting at most
        ``timeout_s`` seconds; after the timeout the newest frame as it is (``after``, or None).

        The ``sync: xr`` loop waits here between ticks, so it must never return ``after`` before
        the timeout. This default (for a source that cannot signal its frames) looks once, sleeps
        out the timeout and looks again: a loop synchronised to it ticks at its maximum period. A
        source that can, wakes the caller when it publishes a frame and sets :attr:`signals_frames`.
        """
        frame = self.latest()
        if frame is None or frame is after:
            time.sleep(timeout_s)
            frame = self.latest()
        return frame

    def release_headset(self) -> str | None:
        """Let go of the headset that drives this session (so the next one to identify may drive).

        Headset selection is sticky: a session keeps its headset until the operator releases it
        (``xrtk run`` wires SIGUSR1 to this), or restarts. Returns the released serial, or None
        when nothing was driving or the source has no notion of several headsets.
        """
        return None


class FrameSignal:
    """How a source's receiving thread wakes a loop waiting in :meth:`XRSource.wait_frame`: the
    thread calls :meth:`publish` after each frame it makes the newest; ``wait_frame`` is
    :meth:`wait` with the source's ``latest``. One condition variable: no polling, no lost wake-up
    (the check and the wait happen under the lock ``publish`` takes)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()

    def publish(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def wait(
        self, latest: Callable[[], XRFrame | None], after: XRFrame | None, timeout_s: float
    ) -> XRFrame | None:
        def fresh() -> bool:
            frame = latest()
            return frame is not None and frame is not after

        with self._cond:
            if not fresh():
                self._cond.wait_for(fresh, timeout_s)
            return latest()


class RobotBackend(Device):
    """A robot: reads joint state, accepts joint position targets (and base velocities)."""

    @property
    @abc.abstractmethod
    def description(self) -> RobotDescription:
        """The robot's joints, limits and kinematic model. Available before ``connect()``."""

    @abc.abstractmethod
    def read(self) -> RobotState:
        """The latest measured state: a new object each call, never modified afterwards (the loop
        hands it to the control modes and the recorder, which may keep it)."""

    @abc.abstractmethod
    def write(self, command: RobotCommand) -> None:
        """Send joint position targets (full vector, no NaN: the safety layer has filled them)."""

    def hold(self) -> None:
        """Stop moving and hold the current position (called on stop, on faults, on e-stop)."""
        state = self.read()
        cmd = RobotCommand(
            state.joint_names, state.position.copy(), np.zeros(3) if self.description.base else None
        )
        self.write(cmd)


class ControlMode(abc.ABC):
    """Maps XR input to targets for the joints it owns.

    ``owned_joints`` is declared before connect so a pipeline can refuse two modes that claim the
    same joint. ``update`` writes targets into ``command`` (only at its own joints; leaving NaN
    means "keep the previous target"). It must be fast: it runs once per tick. ``frame`` and
    ``state`` are read-only (see the module docstring for how long each lives).
    """

    name: str = ""

    @property
    @abc.abstractmethod
    def owned_joints(self) -> tuple[str, ...]:
        """Joint names this mode writes."""

    @property
    def owns_base(self) -> bool:
        """True when this mode writes ``command.base_velocity``."""
        return False

    def start(self, state: RobotState) -> None:
        """Called once after the robot connected, with its first measured state."""

    def claimed_buttons(self) -> list[ButtonClaim]:
        """The controller buttons this mode acts on, one claim per settings field naming one (owner:
        the field's name); the pipeline refuses a button claimed twice."""
        return []

    @abc.abstractmethod
    def update(self, frame: XRFrame | None, state: RobotState, command: RobotCommand, dt: float) -> None:
        """One tick. ``frame`` is None when the operator gate gives no usable XR data (stale, e-stop,
        no headset yet): hold, write nothing."""

    def reset(self) -> None:
        """Forget engagement (after a watchdog stop, an e-stop, a released headset): the next engage
        starts afresh."""

    def report(self) -> dict[str, Any]:
        """What this mode has to say in the run summary (JSON-serialisable)."""
        return {}

    def close(self) -> None:
        pass


@dataclass(slots=True)
class VideoFrame:
    """One image: ``image`` (H, W, 3) uint8 RGB; ``capture_ns`` monotonic ns at capture.

    ``layout`` is "mono" or "sbs" (stereo side by side, left half = left eye).
    """

    image: np.ndarray
    capture_ns: int
    seq: int = 0
    camera: str = ""
    layout: str = "mono"


class VideoSource(Device):
    """A camera (or a render). ``read`` blocks up to ``timeout`` s for the next frame."""

    name: str = ""

    @abc.abstractmethod
    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        """The next frame, or None on timeout."""

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the frames."""
        raise NotImplementedError

    @property
    def fps(self) -> float:
        raise NotImplementedError


class VideoSink(Device):
    """Consumes frames (to a headset, a browser, a file). ``put`` must not block the caller."""

    name: str = ""
    #: names of the video sources this sink takes frames from (empty: all)
    sources: tuple[str, ...] = ()

    @abc.abstractmethod
    def put(self, frame: VideoFrame) -> None:
        """Hand over a frame; drop it rather than block when the sink is behind."""


@dataclass(slots=True)
class RecordSample:
    """What the loop hands the recorder each tick from the operator's first frame on (the recorder
    subsamples to its own fps). Everything in it may be kept past the tick:

    ``state`` is the tick's measured state; ``command`` a read-only copy of what was sent to the
    robot (after the safety layer; its arrays do not change afterwards); ``frame`` the newest XR
    frame (also while the robot holds: stale or e-stopped; None when the source lost its headset);
    ``images`` the newest frame of each video source; ``pressed`` / ``released`` the buttons that
    went down / up this tick (the operator gate's edge events, also while e-stopped, never from a
    stale frame).
    """

    stamp_ns: int
    state: RobotState
    command: RobotCommand
    frame: XRFrame | None
    images: dict[str, VideoFrame]
    pressed: frozenset[Button] = frozenset()
    released: frozenset[Button] = frozenset()


class Recorder(Device):
    """Writes demonstrations. ``add`` is called once per tick and must return quickly."""

    def claimed_buttons(self) -> list[ButtonClaim]:
        """The controller buttons of the episode controls, one claim per settings field naming one
        (owner: the field's name); the pipeline refuses a button claimed twice."""
        return []

    @abc.abstractmethod
    def start_episode(self, task: str | None = None) -> None: ...

    @abc.abstractmethod
    def add(self, sample: RecordSample) -> None: ...

    @abc.abstractmethod
    def end_episode(self) -> None: ...

    @abc.abstractmethod
    def discard_episode(self) -> None: ...
