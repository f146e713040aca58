"""The ``r1-lite`` adapter against a fake roslibpy (Ros, Topic, Message), all in-process."""

from __future__ import annotations

import sys

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.robots.r1_lite import R1LiteBackend, R1LiteSettings
from xrtk.types import RobotCommand

FEEDBACK = {
    "/hdas/feedback_arm_left": {"name": [], "position": [0.1] * 6, "velocity": [0.0] * 6},
    "/hdas/feedback_arm_right": {"name": [], "position": [-0.1] * 6, "velocity": [0.0] * 6},
    "/hdas/feedback_gripper_left": {"position": [100.0]},
    "/hdas/feedback_gripper_right": {"position": [0.0]},
    "/hdas/feedback_torso": {"position": [0.0, 0.2, 0.0], "velocity": [0.0] * 3},
}


@pytest.fixture
def robot(monkeypatch):
    fake_sdks.install(monkeypatch, fake_sdks.roslibpy_modules())
    monkeypatch.setattr(fake_sdks.FakeRos, "feedback", dict(FEEDBACK))
    r = R1LiteBackend(R1LiteSettings(host="127.0.0.1", port=9091), BuildContext(rate_hz=100.0))
    r.connect()
    yield r
    r.close()


def test_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "roslibpy", None)
    r = R1LiteBackend(R1LiteSettings(), BuildContext())
    assert r.description.base and len(r.description.joint_names) == 6 + 6 + 2 + 3
    with pytest.raises(MissingDependencyError, match=r"xrtk\[r1lite\]"):
        r.connect()


def test_feedback_maps_onto_joints_and_units(robot):
    ros = fake_sdks.FakeRos.instances[0]
    assert (ros.host, ros.port) == ("127.0.0.1", 9091)
    s = robot.read()
    d = robot.description
    assert s.position[d.index("left_arm_joint3")] == pytest.approx(0.1)
    assert s.position[d.index("torso_joint2")] == pytest.approx(0.2)
    assert s.position[d.index("left_gripper")] == pytest.approx(0.0)  # 100 = open
    assert s.position[d.index("right_gripper")] == pytest.approx(0.0425)  # 0 = closed
    ros.topics["/hdas/feedback_arm_right"].feed({"position": [0.3] * 6, "velocity": [0.1] * 6})
    assert robot.read().position[d.index("right_arm_joint1")] == pytest.approx(0.3)


def test_commands_joint_states_grippers_and_twist(robot):
    ros = fake_sdks.FakeRos.instances[0]
    d = robot.description
    target = robot.read().position.copy()
    target[d.index("left_arm_joint1")] += 0.005
    target[d.index("left_gripper")] = 0.0425 / 2
    robot.write(RobotCommand(d.joint_names, target, base_velocity=np.array([0.2, -0.1, 3.0])))
    arm = ros.topics["/motion_target/target_joint_state_arm_left"]
    assert arm.message_type == "sensor_msgs/JointState"
    assert arm.published[-1]["name"] == [f"left_arm_joint{i}" for i in range(1, 7)]
    assert arm.published[-1]["position"][0] == pytest.approx(0.105)
    assert ros.topics["/motion_target/target_position_gripper_left"].published[-1]["position"] == [50.0]
    base = ros.topics["/motion_target/target_speed_chassis"]
    assert base.message_type == "geometry_msgs/TwistStamped"
    assert base.published[-1]["twist"] == {
        "linear": {"x": 0.2, "y": -0.1, "z": 0.0},
        "angular": {"x": 0.0, "y": 0.0, "z": 1.0},
    }
    assert robot.health()["base_clamps"] == 1  # 3 rad/s was clamped to 1
    assert len(ros.topics["/motion_target/target_joint_state_torso"].published) == 1
    robot.write(RobotCommand(d.joint_names, target))
    assert (
        len(ros.topics["/motion_target/target_position_gripper_left"].published) == 1
    )  # unchanged: not resent
    robot.hold()
    assert ros.topics["/motion_target/target_speed_chassis"].published[-1]["twist"]["linear"]["x"] == 0.0


def test_no_feedback_is_a_clear_error(monkeypatch):
    fake_sdks.install(monkeypatch, fake_sdks.roslibpy_modules())
    fb = dict(FEEDBACK)
    del fb["/hdas/feedback_torso"]
    monkeypatch.setattr(fake_sdks.FakeRos, "feedback", fb)
    r = R1LiteBackend(R1LiteSettings(feedback_timeout_s=0.05), BuildContext())
    with pytest.raises(DeviceError, match="/hdas/feedback_torso"):
        r.connect()
    assert fake_sdks.FakeRos.instances[0].closed


def test_hostile_targets_never_reach_ros(robot):
    """+-inf and NaN targets keep the previous ones; a non-finite twist publishes a stop."""
    ros = fake_sdks.FakeRos.instances[0]
    d = robot.description
    q = robot.read().position
    bad = q.copy()
    bad[d.index("left_arm_joint1")] = np.inf
    bad[d.index("torso_joint2")] = np.nan
    robot.write(RobotCommand(d.joint_names, bad, base_velocity=np.array([np.nan, 0.1, 0.0])))
    arm = ros.topics["/motion_target/target_joint_state_arm_left"].published[-1]
    assert arm["position"][0] == pytest.approx(q[d.index("left_arm_joint1")])
    twist = ros.topics["/motion_target/target_speed_chassis"].published[-1]["twist"]
    assert twist["linear"] == {"x": 0.0, "y": 0.0, "z": 0.0} and twist["angular"]["z"] == 0.0
    assert robot.health()["non_finite_commands"] == 1


def test_mimic_joints_of_a_user_urdf_reach_the_description(tmp_path):
    """Every FK (safety, IK) follows description.mimic: a user URDF's <mimic> tags must land there."""
    joints = "".join(
        f'<joint name="{n}" type="prismatic"><parent link="l{i}"/><child link="l{i + 1}"/>'
        f'<axis xyz="1 0 0"/><limit lower="0" upper="0.05" effort="1" velocity="1"/>{extra}</joint>'
        for i, (n, extra) in enumerate(
            [
                ("left_gripper", ""),
                ("left_finger_b", '<mimic joint="left_gripper" multiplier="-1" offset="0"/>'),
                ("x_finger", '<mimic joint="not_a_robot_joint" multiplier="1" offset="0"/>'),
            ]
        )
    )
    links = "".join(f'<link name="l{i}"/>' for i in range(4))
    urdf = tmp_path / "r1.urdf"
    urdf.write_text(f'<robot name="r1">{links}{joints}</robot>')
    d = R1LiteBackend(
        R1LiteSettings(urdf=str(urdf), left_ee_frame="", right_ee_frame=""), BuildContext()
    ).description
    assert set(d.mimic) == {"left_finger_b"}  # a follower of a joint the robot does not command is left out
    assert d.mimic["left_finger_b"].leader == "left_gripper" and d.mimic["left_finger_b"].multiplier == -1
