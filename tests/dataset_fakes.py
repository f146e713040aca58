"""Fake devices for the dataset tests: a kinematic arm that follows its targets and a pattern camera."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import ControlMode, RobotBackend, VideoFrame, VideoSource
from xrtk.types import RobotCommand, RobotDescription, RobotState


@dataclass
class ArmSettings:
    joints: int = field(default=14, metadata={"min": 1})


class KinematicArm(RobotBackend):
    """Joints jump to each command (velocity = the step over one tick)."""

    def __init__(self, settings: ArmSettings, ctx=None):
        n = settings.joints
        names = tuple(f"joint_{i}" for i in range(n))
        self._desc = RobotDescription("fake_arm", names, np.full(n, -3.0), np.full(n, 3.0), np.full(n, 100.0))
        self.q = np.zeros(n)
        self.v = np.zeros(n)
        self.writes = 0

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def read(self) -> RobotState:
        return RobotState(self._desc.joint_names, self.q.copy(), self.v.copy(), time.monotonic_ns())

    def write(self, command: RobotCommand) -> None:
        self.v = command.position - self.q
        self.q = command.position.copy()
        self.writes += 1

    def health(self) -> dict:
        return {"writes": self.writes}


@dataclass
class FollowSettings:
    gain: float = 1.0


class FollowController(ControlMode):
    """Every joint follows the right controller's x/y/z and the trigger (a stand-in for IK)."""

    def __init__(self, settings: FollowSettings, ctx=None):
        self.names = ctx.description.joint_names

    @property
    def owned_joints(self):
        return self.names

    def update(self, frame, state, command, dt):
        if frame is None or frame.right is None:
            return
        p = frame.right.pose.position
        for i in range(len(self.names)):
            command.position[i] = float(p[i % 3]) + 0.1 * frame.right.trigger + 0.01 * i


@dataclass
class PatternSettings:
    width: int = 64
    height: int = 48
    fps: float = 50.0


class PatternCamera(VideoSource):
    """A moving colour gradient at ``fps``; frame ``seq`` is encoded in the red level of its first row."""

    def __init__(self, settings: PatternSettings, ctx=None):
        self.s = settings
        self._seq = 0
        self._t0 = 0
        h, w = settings.height, settings.width
        y, x = np.mgrid[0:h, 0:w]
        self._base = np.stack([(x * 255 // max(1, w - 1)), (y * 255 // max(1, h - 1)), np.full_like(x, 128)],
                              axis=-1).astype(np.uint8)

    @property
    def shape(self):
        return (self.s.height, self.s.width)

    @property
    def fps(self):
        return self.s.fps

    def connect(self):
        self._t0 = time.monotonic_ns()

    def read(self, timeout=1.0):
        due = self._t0 + int(self._seq * 1e9 / self.s.fps)
        now = time.monotonic_ns()
        if due > now:
            if (due - now) / 1e9 > timeout:
                time.sleep(timeout)
                return None
            time.sleep((due - now) / 1e9)
        img = np.roll(self._base, self._seq, axis=1)
        self._seq += 1
        return VideoFrame(img, time.monotonic_ns(), self._seq)


@hookimpl
def xrtk_robot_backends():
    return [Plugin("fake-arm", KinematicArm, ArmSettings, "kinematic arm for dataset tests")]


@hookimpl
def xrtk_control_modes():
    return [Plugin("follow", FollowController, FollowSettings, "every joint follows the right controller")]


@hookimpl
def xrtk_video_sources():
    return [Plugin("pattern", PatternCamera, PatternSettings, "moving gradient for dataset tests")]
