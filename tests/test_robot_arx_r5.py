"""The ``arx-r5`` adapter against a fake ``arx_r5_sdk.SingleArm``."""

from __future__ import annotations

import sys

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.kinematics import import_pinocchio
from xrtk.robots.arx_r5 import ArxR5Backend, ArxR5Settings
from xrtk.types import RobotCommand


def test_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "arx_r5_sdk", None)
    r = ArxR5Backend(ArxR5Settings(), BuildContext())
    assert len(r.description.joint_names) == 7
    with pytest.raises(MissingDependencyError, match=r"xrtk\[arx\]"):
        r.connect()


def test_description_urdf_loads_with_pinocchio():
    d = ArxR5Backend(ArxR5Settings(side="left"), BuildContext()).description
    pin = import_pinocchio()
    m = pin.buildModelFromUrdf(d.urdf)
    assert m.existFrame(d.arms["left"].ee_frame)
    assert {m.names[i] for i in range(1, m.njoints)} >= set(d.joint_names)


def test_calls_units_gripper_mapping_and_step_limit(monkeypatch):
    fake_sdks.install(monkeypatch, fake_sdks.arx_modules())
    r = ArxR5Backend(
        ArxR5Settings(can_port="can1", gripper_open=0.0, gripper_closed=5.0, max_joint_speed=0.5),
        BuildContext(rate_hz=100.0),
    )
    r.connect()
    arm = fake_sdks.FakeSingleArm.instances[0]
    assert arm.config == {"can_port": "can1", "type": 0, "num_joints": 7, "dt": 0.01}
    d = r.description
    target = np.zeros(7)
    target[1] = 0.003
    target[6] = 0.0425 / 2  # half closed
    r.write(RobotCommand(d.joint_names, target.copy()))
    assert arm.calls[-2] == ("set_joint_positions", [0.0, 0.003, 0.0, 0.0, 0.0, 0.0])
    assert arm.calls[-1] == ("set_catch_pos", 2.5)
    r.write(RobotCommand(d.joint_names, target.copy()))
    assert arm.names().count("set_catch_pos") == 1  # unchanged: not resent
    assert r.read().position[6] == pytest.approx(0.0425 / 2)
    target[0] = 1.0  # a jump: 0.5 rad/s at 100 Hz lets 5 mrad through
    r.write(RobotCommand(d.joint_names, target.copy()))
    assert arm.calls[-1][1][0] == pytest.approx(0.005)
    assert r.health()["step_clamps"] == 1
    r.write(RobotCommand(d.joint_names, target.copy(), hold=True))
    assert arm.calls[-1] == ("set_joint_positions", list(arm.q[:6]))
    r.close()
    assert "gravity_compensation" not in arm.names() and "protect_mode" not in arm.names()


def test_hostile_targets_never_reach_the_sdk(monkeypatch):
    """NaN and +-inf keep each joint's previous target (the gripper too); the SDK gets finite values."""
    fake_sdks.install(monkeypatch, fake_sdks.arx_modules())
    r = ArxR5Backend(ArxR5Settings(), BuildContext(rate_hz=100.0))
    r.connect()
    arm = fake_sdks.FakeSingleArm.instances[0]
    d = r.description
    q = r.read().position
    bad = q.copy()
    bad[0], bad[1], bad[6] = np.inf, np.nan, -np.inf
    r.write(RobotCommand(d.joint_names, bad))
    sent = [c for c in arm.calls if c[0] == "set_joint_positions"][-1]
    assert sent == ("set_joint_positions", list(q[:6]))
    np.testing.assert_allclose(r.read().position, q)
    assert r.health()["non_finite_commands"] == 1
    r.close()
