"""The ``dynamixel-head`` adapter against a fake dynamixel_sdk (port, packet handler, group sync read/write)."""

from __future__ import annotations

import math
import sys

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.robots.dynamixel_head import DynamixelHeadBackend, DynamixelHeadSettings
from xrtk.types import RobotCommand


def make(monkeypatch, **kw):
    fake_sdks.install(monkeypatch, fake_sdks.dynamixel_modules([3, 4]))
    return DynamixelHeadBackend(
        DynamixelHeadSettings(yaw_id=3, pitch_id=4, port="/dev/ttyFAKE", baudrate=1000000, **kw),
        BuildContext(),
    )


def test_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dynamixel_sdk", None)
    r = DynamixelHeadBackend(DynamixelHeadSettings(), BuildContext())
    assert r.description.head == ("head_yaw", "head_pitch")
    with pytest.raises(MissingDependencyError, match=r"xrtk\[dynamixel\]"):
        r.connect()


def test_connect_sets_position_mode_with_torque_sequence(monkeypatch):
    r = make(monkeypatch, profile_velocity=200)
    r.connect()
    port = fake_sdks.FakePortHandler.instances[0]
    assert port.port_name == "/dev/ttyFAKE" and port.opened and port.baud == 1000000
    log = fake_sdks.FakePortHandler.bus.log
    assert log == [
        ("write1", 3, 64, 0),
        ("write1", 3, 11, 3),
        ("write4", 3, 112, 200),
        ("write1", 3, 64, 1),
        ("write1", 4, 64, 0),
        ("write1", 4, 11, 3),
        ("write4", 4, 112, 200),
        ("write1", 4, 64, 1),
    ]
    r.close()
    assert not port.opened
    assert fake_sdks.FakePortHandler.bus.table[3][64] == 1  # torque stays on: the head holds


def test_goal_ticks_units_signs_and_limits(monkeypatch):
    r = make(monkeypatch, pitch_sign=-1, pitch_limits=(-0.5, 0.8))
    r.connect()
    d = r.description
    log = fake_sdks.FakePortHandler.bus.log
    log.clear()
    r.write(RobotCommand(d.joint_names, np.array([math.pi / 4, 0.3])))
    assert log == [
        ("sync_write", 3, 116, 2048 + 512),
        ("sync_write", 4, 116, 2048 - round(0.3 * 4096 / (2 * math.pi))),
    ]
    np.testing.assert_allclose(r.read().position, [math.pi / 4, 0.3], atol=2 * math.pi / 4096)
    log.clear()
    r.write(RobotCommand(d.joint_names, np.array([0.0, 5.0])))  # pitch far past its limit
    assert log[1] == ("sync_write", 4, 116, 2048 - round(0.8 * 4096 / (2 * math.pi)))
    assert r.health()["limit_clamps"] == 1
    r.close()


def test_comm_failure_is_a_device_error(monkeypatch):
    r = make(monkeypatch)
    monkeypatch.setattr(fake_sdks.FakePacketHandler, "write1ByteTxRx", lambda self, port, i, a, v: (-3001, 0))
    with pytest.raises(DeviceError, match="torque off on servo 3 failed"):
        r.connect()
    assert not fake_sdks.FakePortHandler.instances[0].opened  # closed again after the failure


def test_hostile_targets_keep_the_previous_goal(monkeypatch):
    """NaN (no new target) and +-inf (garbage) keep each servo's previous goal: not a crash, not the limit."""
    r = make(monkeypatch)
    r.connect()
    d = r.description
    r.write(RobotCommand(d.joint_names, np.array([0.2, -0.1])))
    log = fake_sdks.FakePortHandler.bus.log
    before = log[-2:]
    for bad in (np.array([np.inf, np.nan]), np.array([np.nan, -np.inf])):
        log.clear()
        r.write(RobotCommand(d.joint_names, bad))
        assert log == before
    assert r.health()["non_finite_commands"] == 2 and r.health()["limit_clamps"] == 0
    r.close()
