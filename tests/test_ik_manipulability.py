"""The manipulability term m = sqrt(det(J J^T)): exact gradient, and it steers away from singularities."""

from __future__ import annotations

import numpy as np
import pytest
from test_ik_support import UR5_JOINTS, KinematicRobot, context, description_from_urdf

from xrtk.kinematics import KinematicModel
from xrtk.plugins.ik.backends import QPBackend
from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings
from xrtk.robots.models.erd import robot_data_urdf
from xrtk.settings import from_dict
from xrtk.types import ArmDescription, ControllerState, Pose, RobotCommand, XRFrame


@pytest.fixture(scope="module")
def ur5():
    urdf = robot_data_urdf("ur_description/urdf/ur5_robot.urdf")
    return description_from_urdf(urdf, {"right": ArmDescription(UR5_JOINTS, "tool0")}, "ur5")


def manipulability(km: KinematicModel, q: np.ndarray, fid: int) -> float:
    pin = km.pin
    pin.computeJointJacobians(km.model, km.data, km.configuration(q))
    pin.updateFramePlacements(km.model, km.data)
    j = pin.getFrameJacobian(km.model, km.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return float(np.sqrt(max(np.linalg.det(j @ j.T), 0.0)))


def test_gradient_matches_finite_differences(ur5):
    km = KinematicModel.of(ur5)
    fid = km.frame_id("tool0")
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = rng.uniform(-2, 2, 6)
        pin = km.pin
        km.q[:] = q
        pin.computeJointJacobians(km.model, km.data, km.q)
        pin.updateFramePlacements(km.model, km.data)
        j = pin.getFrameJacobian(km.model, km.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        g = QPBackend._manipulability_gradient(j)
        fd = np.array(
            [
                (manipulability(km, q + h, fid) - manipulability(km, q - h, fid)) / 2e-6
                for h in np.eye(6) * 1e-6
            ]
        )
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("backend", ["placo", "qp"])
def test_manipulability_term_moves_away_from_a_wrist_singularity(ur5, backend):
    """Position-only tracking of a still target leaves 3 DoF free: the term uses them to raise m."""
    q0 = np.array([0.0, -1.2, 1.5, -1.8, 0.02, 0.0])  # wrist_2 ~ 0: near the wrist singularity
    km = KinematicModel.of(ur5)
    fid = km.frame_id("tool0")
    out = {}
    for w in (0.0, 1e-2):
        mode = ArmIKMode(
            from_dict(
                ArmIKSettings, {"backend": backend, "tracking": "position", "manipulability_weight": w}
            ),
            context(ur5),
        )
        robot = KinematicRobot(ur5, q0)
        mode.start(robot.read())
        for _ in range(90):
            cmd = RobotCommand.empty(ur5.joint_names)
            mode.update(XRFrame(right=ControllerState(pose=Pose(), grip=1.0)), robot.read(), cmd, 1 / 90)
            robot.write(cmd)
        km.set_configuration(robot.q)
        out[w] = (manipulability(km, robot.q, fid), km.frame(fid)[:3, 3].copy())
    km.set_configuration(q0)
    p0 = km.frame(fid)[:3, 3]
    m0 = manipulability(km, q0, fid)
    assert out[1e-2][0] > 2 * m0 and out[1e-2][0] > 2 * out[0.0][0], (m0, out)
    assert np.linalg.norm(out[1e-2][1] - p0) < 2e-3  # the tool tip stays put
