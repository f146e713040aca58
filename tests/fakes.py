"""Fake devices for tests (they live here, never in the shipped packages)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import ControlMode, RobotBackend
from xrtk.types import RobotCommand, RobotDescription, RobotState


@dataclass
class FakeRobotSettings:
    joints: int = field(default=3, metadata={"min": 1})
    port: str = "/dev/null"
    gain: float = 1.0


class FakeRobot(RobotBackend):
    """A robot whose joints move to each command at once; it records every call."""

    events: list[str] = []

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
