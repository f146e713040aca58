"""The control loop and a robot that holds by itself (a remote robot's link): on the robot's word the
loop resets every control mode and re-seeds its safety layer, so motion resumes on a fresh clutch."""

from __future__ import annotations

import fakes
import numpy as np

from xrtk.capabilities import Interruptible
from xrtk.loop import ControlLoop
from xrtk.pipeline import build_pipeline, load_pipeline

PIPE = """\
rate_hz: 200
xr: {type: synthetic}
robot: {type: fake-robot, joints: 3}
control:
  - {type: sine, joint: j0}
safety: {ramp_s: 0.0}
"""


class HoldingRobot(fakes.FakeRobot, Interruptible):
    """A fake robot that, once told, reports one interruption and has moved meanwhile (held elsewhere)."""

    def __init__(self, settings, ctx=None):
        super().__init__(settings, ctx)
        self.pending = False
        self.asked = 0

    def take_interruption(self) -> bool:
        self.asked += 1
        was, self.pending = self.pending, False
        return was


def _loop(fake_registry):
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=PIPE))
    pipe.robot = HoldingRobot(fakes.FakeRobotSettings(joints=3))
    loop = ControlLoop(pipe)
    loop.connect()
    return loop, pipe.robot, pipe.modes[0]


def test_an_interruption_resets_the_modes_and_reseeds_safety_once(fake_registry):
    loop, robot, mode = _loop(fake_registry)
    try:
        for _ in range(3):
            loop.tick()
        assert mode.resets == 0 and robot.asked == 3
        robot.q = np.array([0.3, -0.2, 0.1])  # where the robot held by itself
        robot.pending = True
        loop.tick()
        assert mode.resets == 1
        # the safety layer starts from the measured (held) position, not the target before the hold
        assert np.allclose(loop.safety.previous[1:], [-0.2, 0.1])
        loop.tick()
        assert mode.resets == 1 and robot.asked == 5
    finally:
        loop.close()


def test_a_robot_without_the_capability_is_never_asked(fake_registry):
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=PIPE))
    loop = ControlLoop(pipe)
    loop.connect()
    try:
        loop.tick()
        assert pipe.modes[0].resets == 0 and not isinstance(pipe.robot, Interruptible)
    finally:
        loop.close()
