"""Fake devices for tests (they live here, never in the shipped packages)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from xrtk.buttons import Button, ButtonClaim
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import ControlMode, Recorder, RobotBackend, VideoFrame, VideoSource, XRSource
from xrtk.types import ControllerState, Pose, RobotCommand, RobotDescription, RobotState, XRFrame


@dataclass
class FakeRobotSettings:
    joints: int = field(default=3, metadata={"min": 1})
    port: str = "/dev/null"
    gain: float = 1.0


class FakeRobot(RobotBackend):
    """A robot whose joints move to each command at once; it records every call."""

    events: ClassVar[list[str]] = []

    def __init__(self, settings: FakeRobotSettings, ctx=None):
        n = settings.joints
        names = tuple(f"j{i}" for i in range(n))
        self._desc = RobotDescription("fake", names, np.full(n, -2.0), np.full(n, 2.0), np.full(n, 1.0))
        self.q = np.zeros(n)
        self.writes: list[np.ndarray] = []
        self.holds = 0
        self.connected = False
        FakeRobot.last = self

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def connect(self) -> None:
        self.connected = True
        FakeRobot.events.append("robot.connect")

    def close(self) -> None:
        self.connected = False
        FakeRobot.events.append("robot.close")

    def read(self) -> RobotState:
        return RobotState(self._desc.joint_names, self.q.copy(), np.zeros_like(self.q))

    def write(self, command: RobotCommand) -> None:
        assert not np.isnan(command.position).any(), "the safety layer must fill NaN targets"
        self.q = command.position.copy()
        self.writes.append(self.q)

    def hold(self) -> None:
        self.holds += 1
        FakeRobot.events.append("robot.hold")
        super().hold()

    def health(self) -> dict:
        return {"writes": len(self.writes), "holds": self.holds}


@dataclass
class SineSettings:
    joint: str = "j0"
    amplitude: float = 0.5
    pause_button: Button | None = None  # claimed, never acted on (for the button ownership check)


class SineMode(ControlMode):
    """Drives one joint along a sine of the right controller's height (a minimal control mode)."""

    def __init__(self, settings: SineSettings, ctx=None):
        self.s = settings
        self.idx = ctx.description.index(settings.joint) if ctx and ctx.description else 0
        self.updates = 0
        self.none_frames = 0
        self.resets = 0

    @property
    def owned_joints(self):
        return (self.s.joint,)

    def claimed_buttons(self):
        b = self.s.pause_button
        return [] if b is None else [ButtonClaim(b, "pause_button", "pauses")]

    def update(self, frame, state, command, dt):
        if frame is None:
            self.none_frames += 1
            return
        self.updates += 1
        command.position[self.idx] = self.s.amplitude * float(frame.right.pose.position[1] + 0.35) * 10

    def reset(self):
        self.resets += 1

    def report(self):
        return {"updates": self.updates, "frames_missing": self.none_frames}


@hookimpl
def xrtk_robot_backends():
    return [Plugin("fake-robot", FakeRobot, FakeRobotSettings, "a fake robot for tests")]


@hookimpl
def xrtk_control_modes():
    return [Plugin("sine", SineMode, SineSettings, "a fake control mode for tests")]


class FakeClock:
    """A monotonic clock in ns that only ``sleep`` advances (for ``ControlLoop(clock=..., sleep=...)``)."""

    def __init__(self, start_ns: int = 1_000_000_000):
        self.ns = start_ns

    def __call__(self) -> int:
        return self.ns

    def sleep(self, seconds: float) -> None:
        self.ns += max(1, round(seconds * 1e9))

    def advance(self, seconds: float) -> None:
        self.ns += round(seconds * 1e9)


def controller_frame(height: float = -0.35) -> XRFrame:
    """A frame with both controllers at ``height`` (what SineMode reads)."""
    pose = Pose(np.array([0.2, height, -0.3]), np.array([0.0, 0.0, 0.0, 1.0]))
    return XRFrame(left=ControllerState(pose=pose), right=ControllerState(pose=pose), source="fake")


class ScriptXR(XRSource):
    """An XR source driven by the test: ``None`` for the first ``silent`` calls, then a frame received
    now (by ``clock``) on each call until ``fresh_calls`` frames were delivered, then that last frame
    again (it ages). ``go`` (an Event), when given, holds back every frame until it is set; ``polled``
    is set once ``latest()`` ran ``poll_mark`` times."""

    def __init__(
        self,
        clock=time.monotonic_ns,
        silent: int = 0,
        fresh_calls: int | None = None,
        go: threading.Event | None = None,
        live: bool = True,
        poll_mark: int = 3,
    ):
        self.clock, self.silent, self.fresh_calls, self.go, self.live = clock, silent, fresh_calls, go, live
        self.calls = 0
        self.delivered = 0
        self.poll_mark = poll_mark
        self.polled = threading.Event()
        self.frame: XRFrame | None = None
        self.released: list[str] = []
        self.serial: str | None = "SN-1"

    def latest(self):
        self.calls += 1
        if self.calls >= self.poll_mark:
            self.polled.set()
        if (self.go is not None and not self.go.is_set()) or self.calls <= self.silent:
            return None
        if self.fresh_calls is None or self.delivered < self.fresh_calls:
            self.frame = controller_frame(-0.35 + 0.001 * self.delivered)
            self.frame.recv_ns, self.frame.seq = self.clock(), self.delivered
            self.delivered += 1
        return self.frame

    def release_headset(self):
        if self.serial is None:
            return None
        self.released.append(self.serial)
        return self.serial


class ClockedOperator(XRSource):
    """The synthetic operator on an injected clock: the frame of the current control period k (one per
    ``period_ns`` since the first call), received now; after ``stop_s`` the last frame stays (it ages)."""

    live = False

    def __init__(self, operator, clock, period_ns: int, stop_s: float = float("inf")):
        self.operator, self.clock, self.period_ns, self.stop_s = operator, clock, period_ns, stop_s
        self.t0: int | None = None
        self.frame: XRFrame | None = None

    def latest(self):
        now = self.clock()
        self.t0 = now if self.t0 is None else self.t0
        t = (now - self.t0) // self.period_ns * self.period_ns / 1e9
        if t <= self.stop_s and (self.frame is None or self.frame.predict_time_us != t * 1e6):
            self.frame = self.operator.frame_at(t)
            self.frame.recv_ns = now
        return self.frame


@dataclass
class FakeVideoSettings:
    pass


class DelayedVideo(VideoSource):
    """A camera whose first image waits for ``go`` (an Event); ``asked`` is set on the first read."""

    def __init__(self, settings=None, ctx=None):
        self.go = threading.Event()
        self.asked = threading.Event()

    def read(self, timeout: float = 1.0):
        self.asked.set()
        if not self.go.wait(timeout):
            return None
        time.sleep(0.005)  # a camera's frame period, so the hub thread does not spin
        return VideoFrame(np.zeros((4, 4, 3), np.uint8), time.monotonic_ns())


@dataclass
class FakeRecorderSettings:
    start_stop_button: Button | None = None


class FakeRecorder(Recorder):
    """Keeps every sample the loop hands it."""

    def __init__(self, settings=None, ctx=None):
        self.s = settings or FakeRecorderSettings()
        self.samples: list = []

    def claimed_buttons(self):
        b = self.s.start_stop_button
        return [] if b is None else [ButtonClaim(b, "start_stop_button", "starts and stops an episode")]

    def start_episode(self, task=None):
        pass

    def add(self, sample):
        self.samples.append(sample)

    def end_episode(self):
        pass

    def discard_episode(self):
        pass


@hookimpl
def xrtk_video_sources():
    return [Plugin("fake-video", DelayedVideo, FakeVideoSettings, "a camera the test releases")]


@hookimpl
def xrtk_recorders():
    return [Plugin("fake-recorder", FakeRecorder, FakeRecorderSettings, "keeps the samples")]
