"""The ``mujoco`` backend's command path: the servo command with velocity feed-forward, the clamp,
what a hold does to it, and a read state that never aliases the simulation or the command."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.interfaces import BuildContext
from xrtk.robots.mujoco import MujocoBackend, MujocoSettings
from xrtk.types import RobotCommand

RATE = 90.0


@pytest.fixture
def robot():
    r = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext(rate_hz=RATE))
    r.connect()
    yield r
    r.close()


def _ff(r: MujocoBackend) -> np.ndarray:
    return np.array([kv / kp for kp, kv in (r.scene.gains.get(j, (100.0, 5.0)) for j in r.scene.joints)])


def test_servo_command_is_the_clamped_target_plus_feed_forward(robot):
    names, desc = robot.description.joint_names, robot.description
    home = robot.read().position
    a = home + 0.01
    b = home + 0.03
    b[0] = desc.upper[0] + 1.0  # beyond its limit: clamped
    robot.write(RobotCommand(names, a.copy()))
    np.testing.assert_allclose(robot.data.ctrl[robot._act], a, atol=1e-12)  # first write: no velocity yet
    cmd = RobotCommand(names, b.copy())
    robot.write(cmd)
    clamped = np.clip(b, desc.lower, desc.upper)
    want = clamped + _ff(robot) * (clamped - a) * RATE
    np.testing.assert_allclose(robot.data.ctrl[robot._act], want, atol=1e-9)
    cmd.position[:] = 0.0  # the backend keeps no reference to the command's array
    robot.write(RobotCommand(names, clamped.copy()))
    np.testing.assert_allclose(
        robot.data.ctrl[robot._act], clamped, atol=1e-9
    )  # standing still: no feed-forward


def test_a_hold_servos_to_the_measured_joints_and_moves_on_from_them(robot):
    names = robot.description.joint_names
    home = robot.read().position
    robot.write(RobotCommand(names, home + 0.02))
    held = robot.data.qpos[robot._qadr].copy()  # where the joints are when the hold arrives
    robot.write(RobotCommand(names, home, hold=True))
    np.testing.assert_allclose(robot.data.ctrl[robot._act], held, atol=1e-12)  # no velocity: stay
    t = np.clip(home + 0.04, robot.description.lower, robot.description.upper)
    robot.write(RobotCommand(names, t.copy()))  # the velocity is taken from the held position on
    np.testing.assert_allclose(robot.data.ctrl[robot._act], t + _ff(robot) * (t - held) * RATE, atol=1e-9)
    robot.hold()  # the backend's own hold forgets the previous target: the next write has no velocity
    robot.write(RobotCommand(names, t.copy()))
    np.testing.assert_allclose(robot.data.ctrl[robot._act], t, atol=1e-12)


def test_a_read_state_never_aliases_the_simulation(robot):
    names = robot.description.joint_names
    s = robot.read()
    before = s.position.copy(), s.velocity.copy(), s.effort.copy()
    robot.write(RobotCommand(names, s.position + 0.05))
    for now, then in zip((s.position, s.velocity, s.effort), before):
        np.testing.assert_array_equal(now, then)  # the simulation moved on, the state did not
    s.position[:] = 99.0
    assert not np.any(robot.data.qpos[robot._qadr] == 99.0)
