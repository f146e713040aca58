"""Shared helpers for the control-mode tests: robot descriptions on example-robot-data models, a
kinematic robot (the measured state is the last command, optionally lagging), and an arm-ik mode
stepped on controller frames. No tests here."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xrtk.interfaces import BuildContext
from xrtk.kinematics import build_model, strip_geometry
from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings
from xrtk.robots.models.erd import robot_data_urdf
from xrtk.robots.models.parts import UR5E_JOINTS
from xrtk.robots.models.urdf import merge_urdf, prefixed_urdf
from xrtk.settings import from_dict
from xrtk.types import (
    ArmDescription,
    ControllerState,
    GripperDescription,
    Pose,
    RobotCommand,
    RobotDescription,
    RobotState,
    XRFrame,
    axis_angle_matrix,
    matrix_to_quat,
)

UR5_JOINTS = UR5E_JOINTS  # the UR5 and UR5e share joint names
UR5_HOME = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])


def description_from_urdf(
    urdf: str, arms: dict[str, ArmDescription], name: str = "test", extra_joints: tuple[str, ...] = ()
) -> RobotDescription:
    model = build_model(urdf)
    names, lo, hi, vel = [], [], [], []
    for jid in range(1, model.njoints):
        j = model.joints[jid]
        if j.nq != 1:
            continue
        names.append(model.names[jid])
        lo.append(max(model.lowerPositionLimit[j.idx_q], -2 * np.pi))
        hi.append(min(model.upperPositionLimit[j.idx_q], 2 * np.pi))
        vel.append(min(model.velocityLimit[j.idx_v], 3.0) or 2.0)
    for e in extra_joints:
        names.append(e)
        lo.append(0.0)
        hi.append(0.04)
        vel.append(1.0)
    return RobotDescription(
        name, tuple(names), np.array(lo), np.array(hi), np.array(vel), urdf=urdf, arms=arms
    )


def dual_ur5(tmp_path: Path) -> RobotDescription:
    """Two UR5 arms 0.6 m apart facing +X (joint names prefixed left_/right_), grippers as extra joints."""
    ur5 = strip_geometry(Path(robot_data_urdf("ur_description/urdf/ur5_robot.urdf")).read_text())
    mounts = {"left_": (0, 0.3, 0.8), "right_": (0, -0.3, 0.8)}
    world = ("world", '<robot name="world"><link name="world"/></robot>')
    parts = [(p, prefixed_urdf(ur5, p, xyz, (0, 0, np.pi))) for p, xyz in mounts.items()]
    text = merge_urdf("dual_ur5", [world, *parts])
    path = tmp_path / "dual_ur5.urdf"
    path.write_text(text)
    arms = {
        s: ArmDescription(
            tuple(s + "_" + j for j in UR5_JOINTS),
            s + "_tool0",
            GripperDescription(s + "_finger", 0.04, 0.0),
            s + "_forearm_link",
        )
        for s in ("left", "right")
    }
    return description_from_urdf(str(path), arms, "dual_ur5", extra_joints=("left_finger", "right_finger"))


def ur5_home(desc: RobotDescription) -> np.ndarray:
    q = np.zeros(len(desc.joint_names))
    for arm in desc.arms.values():
        q[desc.indices(arm.joints)] = UR5_HOME
    return q


class KinematicRobot:
    """Measured state = commanded state ``lag`` ticks later (NaN keeps the previous target)."""

    def __init__(self, desc: RobotDescription, q0: np.ndarray, lag: int = 0):
        self.desc = desc
        self.q = q0.copy()
        self.queue = [q0.copy()] * lag

    def read(self) -> RobotState:
        return RobotState(self.desc.joint_names, self.q.copy(), np.zeros_like(self.q))

    def write(self, command: RobotCommand) -> None:
        target = np.where(
            np.isnan(command.position), self.queue[-1] if self.queue else self.q, command.position
        )
        self.queue.append(target)
        self.q = self.queue.pop(0)


def context(desc: RobotDescription, rate_hz: float = 90.0) -> BuildContext:
    return BuildContext(rate_hz=rate_hz, description=desc)


BACKENDS = [{"backend": "placo"}, {"backend": "qp", "solver": "osqp"}, {"backend": "qp", "solver": "daqp"}]
DT = 1 / 90


def make(desc: RobotDescription, **kw) -> tuple[ArmIKMode, KinematicRobot]:
    """An arm-ik mode with settings ``kw`` on a kinematic robot at the UR5 home pose."""
    mode = ArmIKMode(from_dict(ArmIKSettings, kw), context(desc))
    robot = KinematicRobot(desc, ur5_home(desc))
    mode.start(robot.read())
    return mode, robot


def step(mode: ArmIKMode, robot: KinematicRobot, frame: XRFrame | None) -> RobotCommand:
    cmd = RobotCommand.empty(robot.desc.joint_names)
    mode.update(frame, robot.read(), cmd, DT)
    robot.write(cmd)
    return cmd


def frame(left=None, right=None, grip=1.0, trigger=0.0) -> XRFrame:
    """Controllers at headset-frame poses (position, optional (axis, angle))."""

    def ctrl(p):
        if p is None:
            return ControllerState(pose=Pose(np.zeros(3)), grip=0.0, trigger=trigger)
        pos, rot = (p, None) if not isinstance(p, tuple) else p
        q = matrix_to_quat(axis_angle_matrix(*rot)) if rot else np.array([0, 0, 0, 1.0])
        return ControllerState(pose=Pose(np.asarray(pos, float), q), grip=grip, trigger=trigger)

    return XRFrame(left=ctrl(left), right=ctrl(right))
