"""The ``ur`` adapter against a fake ur_rtde (rtde_control / rtde_receive) and a loopback Robotiq URCap."""

from __future__ import annotations

import sys

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.robots.models.parts import UR5E_JOINTS
from xrtk.robots.ur import URArmSettings, URBackend, URSettings, gripper_to_counts
from xrtk.types import RobotCommand


@pytest.fixture
def gripper():
    g = fake_sdks.FakeRobotiq()
    yield g
    g.close()


def make(monkeypatch, gripper, **kw):
    fake_sdks.install(monkeypatch, fake_sdks.ur_modules())
    arms = {
        "left": URArmSettings(host="127.0.0.1", gripper_port=gripper.port, mount_xyz=(0, 0.3, 0.8)),
        "right": URArmSettings(host="127.0.0.2", gripper=False, mount_xyz=(0, -0.3, 0.8)),
    }
    return URBackend(URSettings(arms=arms, **kw), BuildContext(rate_hz=100.0))


def test_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import fails
    r = URBackend(URSettings(), BuildContext())
    assert r.description.arms["right"].ee_frame == "right_ee"  # description needs no SDK
    with pytest.raises(MissingDependencyError, match=r'pip install "xrtk\[ur\]"'):
        r.connect()


def test_dual_arm_two_rtde_instances_servoj_units_and_gripper(monkeypatch, gripper):
    r = make(monkeypatch, gripper, speed=0.4, acceleration=0.6, lookahead_time=0.05, gain=500.0)
    d = r.description
    assert d.joint_names[:7] == (*(f"left_{j}" for j in UR5E_JOINTS), "left_gripper")
    assert (
        " ".join(UR5E_JOINTS)
        == "shoulder_pan_joint shoulder_lift_joint elbow_joint wrist_1_joint wrist_2_joint wrist_3_joint"
    )
    r.connect()
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}
    assert set(ctl) == {"127.0.0.1", "127.0.0.2"} and ctl["127.0.0.1"].frequency == 500.0
    assert gripper.lines[:2] == ["SET ACT 1", "SET GTO 1"] and "SET SPE 255 FOR 100" in gripper.lines
    s = r.read()
    target = s.position.copy()
    target[d.index("left_elbow_joint")] += 0.005
    target[d.index("left_gripper")] = 0.0425  # closed
    r.write(RobotCommand(d.joint_names, target))
    name, q, speed, acc, dt, look, gain = ctl["127.0.0.1"].calls[-1]
    assert name == "servoJ" and (speed, acc, dt, look, gain) == (0.4, 0.6, 0.01, 0.05, 500.0)
    np.testing.assert_allclose(q, target[d.indices(d.arms["left"].joints)])
    assert ctl["127.0.0.2"].calls[-1][0] == "servoJ"
    assert "SET POS 255" in gripper.lines
    r.write(RobotCommand(d.joint_names, target))
    assert gripper.lines.count("SET POS 255") == 1  # unchanged gripper target: not resent
    assert r.read().position[d.index("left_gripper")] == pytest.approx(0.0425)  # GET POS read back
    r.close()
    assert ctl["127.0.0.1"].names()[-3:] == ["servoStop", "stopScript", "disconnect"]
    r.close()  # twice is fine


def test_step_limit_under_the_safety_layer(monkeypatch, gripper):
    r = make(monkeypatch, gripper, max_joint_speed=0.5)
    d = r.description
    r.connect()
    s = r.read()
    target = s.position.copy()
    i = d.index("right_shoulder_pan_joint")
    target[i] += 1.0  # a jump
    r.write(RobotCommand(d.joint_names, target))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}["127.0.0.2"]
    q = ctl.calls[-1][1]
    assert q[0] - s.position[i] == pytest.approx(0.5 * 0.01)  # 0.5 rad/s at 100 Hz
    assert r.health()["step_clamps"] == 1
    r.close()


def test_hold_stops_servoing_and_resumes_from_measured(monkeypatch, gripper):
    r = make(monkeypatch, gripper)
    d = r.description
    r.connect()
    s = r.read()
    r.write(RobotCommand(d.joint_names, s.position.copy(), hold=True))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}["127.0.0.1"]
    assert ctl.calls[-1] == ("servoStop", 10.0)
    ctl.receive.q = ctl.receive.q + 0.2  # someone moved the arm while it held
    r.write(RobotCommand(d.joint_names, r.read().position))
    np.testing.assert_allclose(ctl.calls[-1][1], ctl.receive.q)  # no jump back to the old target
    r.close()


def test_settings_bounds_follow_ur_rtde_ranges():
    from xrtk.settings import field_docs

    docs = {name: doc for name, _, _, doc in field_docs(URSettings)}
    assert "look-ahead" in docs["lookahead_time"]
    import dataclasses

    meta = {f.name: f.metadata for f in dataclasses.fields(URSettings)}
    assert (meta["lookahead_time"]["min"], meta["lookahead_time"]["max"]) == (0.03, 0.2)
    assert (meta["gain"]["min"], meta["gain"]["max"]) == (100.0, 2000.0)
    assert (
        gripper_to_counts(-1.0) == 0 and gripper_to_counts(1.0) == 255 and gripper_to_counts(0.02125) == 128
    )


def test_hostile_targets_never_reach_servoj(monkeypatch, gripper):
    """NaN ("no new target") and +-inf (garbage) keep each joint's previous target; servoJ gets finite values."""
    r = make(monkeypatch, gripper)
    d = r.description
    r.connect()
    s = r.read()
    r.write(RobotCommand(d.joint_names, s.position.copy()))
    bad = s.position.copy()
    bad[d.index("left_elbow_joint")] = np.inf
    bad[d.index("right_elbow_joint")] = np.nan
    bad[d.index("left_gripper")] = -np.inf
    r.write(RobotCommand(d.joint_names, bad))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}
    np.testing.assert_allclose(ctl["127.0.0.1"].calls[-1][1], s.position[d.indices(d.arms["left"].joints)])
    np.testing.assert_allclose(ctl["127.0.0.2"].calls[-1][1], s.position[d.indices(d.arms["right"].joints)])
    assert r.health()["non_finite_commands"] == 1
    r.close()
