"""Elbow position task on a redundant 7-DoF arm (Panda): the elbow follows the tracker, the hand stays."""

from __future__ import annotations

import numpy as np
import pytest
from test_ik_support import KinematicRobot, context, description_from_urdf

from xrtk.frames import DEFAULT_MAPPING
from xrtk.kinematics import KinematicModel
from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings
from xrtk.robots.models.erd import robot_data_urdf
from xrtk.settings import from_dict
from xrtk.types import ArmDescription, ControllerState, Pose, RobotCommand, TrackerState, XRFrame

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
PANDA_READY = np.array([0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8])


@pytest.fixture(scope="module")
def panda():
    urdf = robot_data_urdf("panda_description/urdf/panda.urdf")
    arm = ArmDescription(PANDA_JOINTS, "panda_hand", None, "panda_link4")
    return description_from_urdf(urdf, {"right": arm}, "panda")


def run(panda, backend, elbow: bool, shift_xr=(-0.12, 0.0, 0.0), ticks=240, arms=None):
    kw = {"backend": backend}
    if arms is not None:
        kw["arms"] = arms
    elif elbow:
        kw["arms"] = {"right": {"elbow": {"source": "tracker", "serial": "T1", "weight": 0.02}}}
    mode = ArmIKMode(from_dict(ArmIKSettings, kw), context(panda))
    q0 = np.zeros(len(panda.joint_names))
    q0[panda.indices(PANDA_JOINTS)] = PANDA_READY
    robot = KinematicRobot(panda, q0)
    mode.start(robot.read())
    fk = KinematicModel.of(panda)
    fk.set_configuration(q0)
    hand0 = fk.frame(fk.frame_id("panda_hand")).copy()
    elbow0 = fk.frame(fk.frame_id("panda_link4"))[:3, 3].copy()
    for k in range(ticks):
        s = min(k / 90, 1.0)
        tracker = TrackerState("T1", Pose(np.array(shift_xr) * s))
        f = XRFrame(right=ControllerState(pose=Pose(np.zeros(3)), grip=1.0), trackers={"T1": tracker})
        cmd = RobotCommand.empty(panda.joint_names)
        mode.update(f, robot.read(), cmd, 1 / 90)
        robot.write(cmd)
    fk.set_configuration(robot.q)
    hand = fk.frame(fk.frame_id("panda_hand"))
    elbow_p = fk.frame(fk.frame_id("panda_link4"))[:3, 3]
    return hand0, hand, elbow0, elbow_p


@pytest.mark.parametrize("backend", ["placo", "qp"])
def test_elbow_task_moves_the_elbow_not_the_hand(panda, backend):
    hand0, hand, elbow0, elbow = run(panda, backend, elbow=True)
    wanted = DEFAULT_MAPPING.vector(
        np.array([-0.12, 0.0, 0.0])
    )  # headset -X = robot +Y (out of the arm plane)
    moved = elbow - elbow0
    assert np.linalg.norm(moved) > 0.03, moved  # the elbow swung along its self-motion circle ...
    assert moved @ wanted / np.linalg.norm(wanted) > 0.03  # ... toward the tracker's displacement
    assert np.linalg.norm(hand[:3, 3] - hand0[:3, 3]) < 1e-3  # while the hand stays within 1 mm
    r = hand[:3, :3] @ hand0[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 0.2


def test_without_the_elbow_task_the_elbow_stays(panda):
    _, _, elbow0, elbow = run(panda, "placo", elbow=False)
    assert np.linalg.norm(elbow - elbow0) < 0.005


def test_links_list_equals_the_elbow_shorthand_and_is_validated(panda):
    """``links:`` names any link; one entry on the elbow link behaves exactly like ``elbow:``."""
    links = {
        "right": {"links": [{"source": "tracker", "serial": "T1", "frame": "panda_link4", "weight": 0.02}]}
    }
    a = run(panda, "placo", elbow=True)
    b = run(panda, "placo", elbow=False, arms=links)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-12)
    with pytest.raises(ValueError, match="name the robot link"):
        ArmIKMode(
            from_dict(ArmIKSettings, {"arms": {"right": {"links": [{"body_joint": "right_elbow"}]}}}),
            context(panda),
        )
    with pytest.raises(ValueError, match="name the motion tracker"):
        ArmIKMode(
            from_dict(
                ArmIKSettings, {"arms": {"right": {"links": [{"source": "tracker", "frame": "panda_link4"}]}}}
            ),
            context(panda),
        )
