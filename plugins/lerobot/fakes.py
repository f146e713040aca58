"""Stand-in devices for ``xrtk bench record`` and the dataset tests: an arm, a control mode, a camera.

Not an entry point (never offered in pipelines); register the module in a registry of your own::

    reg.register(fakes, name="xrtk:lerobot-fakes", distribution="xrtk", version="0")

gives robot ``fake-arm``, control mode ``follow`` and video source ``pattern``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import ControlMode, RobotBackend, VideoFrame, VideoSource
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotDescription, RobotState


@dataclass
class ArmSettings:
    joints: int = setting(14, "number of joints (joint_0 ...)", min=1)


class KinematicArm(RobotBackend):
    """Joints jump to each command (velocity = the step over one tick); ``writes`` counts commands."""

    def __init__(self, settings: ArmSettings, ctx: Any = None):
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
    gain: float = setting(1.0, "scale of every joint's target")


class FollowController(ControlMode):
    """Every joint follows the right controller's x/y/z and the trigger (a cheap stand-in for IK)."""

    def __init__(self, settings: FollowSettings, ctx: Any = None):
        self.names = ctx.description.joint_names
        self.gain = settings.gain

    @property
    def owned_joints(self) -> tuple[str, ...]:
        return self.names

    def update(self, frame: Any, state: RobotState, command: RobotCommand, dt: float) -> None:
        if frame is None or frame.right is None:
            return
        p = frame.right.pose.position
        for i in range(len(self.names)):
            command.position[i] = self.gain * (float(p[i % 3]) + 0.1 * frame.right.trigger + 0.01 * i)


@dataclass
class PatternSettings:
    width: int = setting(64, "image width (pixels)", min=1)
    height: int = setting(48, "image height (pixels)", min=1)
    fps: float = setting(50.0, "frames per second", min=0.1)


class PatternCamera(VideoSource):
    """A moving colour pattern at ``fps``: 25 precomputed frames in turn, so the camera costs almost nothing.

    Consecutive frames always differ, and no frame is a uniform colour.
    """

    FRAMES = 25

    def __init__(self, settings: PatternSettings, ctx: Any = None):
        self.s = settings
        h, w = settings.height, settings.width
        y, x = np.mgrid[0:h, 0:w]
        self._frames = [
            np.stack([(x + 7 * i) % 256, (y + 3 * i) % 256, ((x + y) // 2 + 11 * i) % 256], -1).astype(
                np.uint8
            )
            for i in range(self.FRAMES)
        ]
        self._t0 = 0
        self._seq = 0

    @property
    def shape(self) -> tuple[int, int]:
        return (self.s.height, self.s.width)

    @property
    def fps(self) -> float:
        return self.s.fps

    def connect(self) -> None:
        self._t0 = time.monotonic_ns()

    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        due = self._t0 + int(self._seq * 1e9 / self.s.fps)
        now = time.monotonic_ns()
        if due > now:  # pace the frames like a camera
            if (due - now) / 1e9 > timeout:
                time.sleep(timeout)
                return None
            time.sleep((due - now) / 1e9)
        self._seq += 1
        return VideoFrame(self._frames[self._seq % self.FRAMES], time.monotonic_ns(), self._seq)


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [Plugin("fake-arm", KinematicArm, ArmSettings, "kinematic arm (benchmarks and tests)")]


@hookimpl
def xrtk_control_modes() -> list[Plugin]:
    return [Plugin("follow", FollowController, FollowSettings, "every joint follows the right controller")]


@hookimpl
def xrtk_video_sources() -> list[Plugin]:
    return [
        Plugin("pattern", PatternCamera, PatternSettings, "moving precomputed pattern (benchmarks and tests)")
    ]
