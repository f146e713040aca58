"""The interfaces every plugin implements. Small on purpose; units are in the docstrings.

Every concrete class is constructed as ``cls(settings, ctx)``: ``settings`` is an instance of the
plugin's settings dataclass (already validated), ``ctx`` the :class:`BuildContext`. Construction
must not touch hardware; ``connect()`` does. The loop calls plain methods at control rate.
"""

from __future__ import annotations

import abc
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from xrtk.frames import FrameMapping
from xrtk.types import RobotCommand, RobotDescription, RobotState, XRFrame

if TYPE_CHECKING:
    from xrtk.video import VideoHub


@dataclass
class BuildContext:
    """What a plugin may know about the pipeline it is built into.

    ``robot`` is the robot backend instance (built first, not yet connected) and ``description``
    its :class:`RobotDescription`; ``pipeline_dir`` resolves relative paths in settings;
    ``rate_hz`` is the control rate; ``video`` gives access to the latest frame of each video source.
    """

    pipeline_dir: Path = field(default_factory=Path.cwd)
    rate_hz: float = 90.0
    mapping: FrameMapping = field(default_factory=FrameMapping)
    robot: RobotBackend | None = None
    description: RobotDescription | None = None
    video: VideoHub | None = None
    task: str = ""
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

    @abc.abstractmethod
    def latest(self) -> XRFrame | None:
        """The newest frame received so far (None before the first one). Never blocks."""

    def age_s(self) -> float:
        """Seconds since the newest frame was received (inf before the first)."""
        import time

        f = self.latest()
        return float("inf") if f is None else (time.monotonic_ns() - f.recv_ns) / 1e9

    def release_headset(self) -> str | None:
        """Let go of the headset that drives this session (so the next one to identify may drive).

        Headset selection is sticky: a session keeps its headset until the operator releases it
        (``xrtk run`` wires SIGUSR1 to this), or restarts. Returns the released serial, or None
        when nothing was driving or the source has no notion of several headsets.
        """
        return None


class RobotBackend(Device):
    """A robot: reads joint state, accepts joint position targets (and base velocities)."""

    @property
    @abc.abstractmethod
    def description(self) -> RobotDescription:
        """The robot's joints, limits and kinematic model. Available before ``connect()``."""

    @abc.abstractmethod
    def read(self) -> RobotState:
        """The latest measured state."""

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
    means "keep the previous target"). It must be fast: it runs once per tick.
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

    @abc.abstractmethod
    def update(self, frame: XRFrame | None, state: RobotState, command: RobotCommand, dt: float) -> None:
        """One tick. ``frame`` is None when there is no fresh XR data (hold: write nothing)."""

    def reset(self) -> None:
        """Forget engagement (after a watchdog stop or e-stop): the next engage starts afresh."""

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
    """What the loop hands the recorder each tick (the recorder subsamples to its own fps)."""

    stamp_ns: int
    state: RobotState
    command: RobotCommand
    frame: XRFrame | None
    images: dict[str, VideoFrame]


class Recorder(Device):
    """Writes demonstrations. ``add`` is called once per tick and must return quickly."""

    @abc.abstractmethod
    def start_episode(self, task: str | None = None) -> None: ...

    @abc.abstractmethod
    def add(self, sample: RecordSample) -> None: ...

    @abc.abstractmethod
    def end_episode(self) -> None: ...

    @abc.abstractmethod
    def discard_episode(self) -> None: ...
