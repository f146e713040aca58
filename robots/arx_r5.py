"""Robot backend ``arx-r5``: an ARX R5 arm (6 joints + gripper) through the vendor SDK ``arx-r5-sdk`` over CAN.

``connect()`` builds ``arx_r5_sdk.SingleArm({"can_port", "type", "num_joints": 7, "dt"})``;
every ``write()`` sends ``set_joint_positions(q[6])`` (rad) after a per-tick step limit and, when the
gripper target changed, ``set_catch_pos(value)`` in the SDK's gripper units, mapped linearly from
the description's gripper joint (0 open .. 0.0425 m closed) onto ``gripper_open .. gripper_closed``.
``read()`` uses ``get_joint_positions()`` / ``get_joint_velocities()`` (the 7th value, when present,
is the gripper). ``hold()`` re-sends the measured joints; ``close()`` holds and leaves the arm's
mode alone (it never switches to gravity compensation by itself). The kinematic model is authored
from the joint origins of the SDK's R5 URDF (primitive geometry); joint limits are conservative
defaults: set ``lower``/``upper`` from your arm's manual. ``pip install "xrtk[arx]"``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext
from xrtk.robots.hardware import GripperScale, HardwareBackend
from xrtk.robots.models.parts import ARM_COLOR, JOINT_COLOR, add_parallel_gripper
from xrtk.robots.models.scene import Scene
from xrtk.robots.models.urdf import Geom, UrdfRobot, segment
from xrtk.settings import setting
from xrtk.types import ArmDescription, RobotCommand, RobotState

#: joint origins (xyz, rpy) and axes of the R5, as published in the SDK's R5 URDF
R5_JOINTS = (
    ((0.0, 0.0, 0.0565), (0.0, 0.0, 0.0), (0, 0, 1)),
    ((0.02, 0.0, 0.047), (0.0, 0.0, 0.0), (0, 1, 0)),
    ((-0.264, 0.0, 0.0), (3.1416, 0.0, 0.0), (0, 1, 0)),
    ((0.245, 0.0, -0.06), (0.0, 0.0, 0.0), (0, 1, 0)),
    ((0.06775, -5e-05, -0.0865), (0.0, 0.0, 0.0), (0, 0, 1)),
    ((0.02895, 0.0, 0.0865), (3.1416, 0.0, 0.0), (1, 0, 0)),
)
R5_LOWER = (-2.6, -0.1, -0.1, -1.6, -1.6, -2.0)
R5_UPPER = (2.6, 3.6, 3.0, 1.6, 1.6, 2.0)


@dataclass
class ArxR5Settings:
    """One ARX R5 on a CAN interface. Angles in rad."""

    side: str = setting("right", "arm name (joint prefix and description side)")
    can_port: str = setting("can0", "SocketCAN interface of the arm")
    sdk_type: int = setting(0, "the SDK's config 'type' (0 or 1, see the SDK's README)", min=0, max=1)
    max_joint_speed: float = setting(1.0, "the adapter's own per-tick step limit (rad/s)", min=0.0)
    gripper: bool = setting(True, "drive the arm's gripper")
    gripper_open: float = setting(0.0, "set_catch_pos value for an open gripper (SDK units)")
    gripper_closed: float = setting(5.0, "set_catch_pos value for a closed gripper (SDK units)")
    lower: tuple[float, float, float, float, float, float] = setting(R5_LOWER, "joint lower limits (rad)")
    upper: tuple[float, float, float, float, float, float] = setting(R5_UPPER, "joint upper limits (rad)")
    velocity_limit: float = setting(3.0, "joint velocity limit for the safety layer (rad/s)", min=0.0)


def r5_scene(s: ArxR5Settings) -> Scene:
    robot = UrdfRobot("arx_r5")
    p = f"{s.side}_"
    robot.link(
        f"{p}base_link", mass=0.5, geoms=[Geom("cylinder", (0.045, 0.05), (0, 0, 0.025), rgba=JOINT_COLOR)]
    )
    prev = f"{p}base_link"
    joints = []
    for i, (xyz, rpy, axis) in enumerate(R5_JOINTS):
        name, link = f"{p}joint{i + 1}", f"{p}link{i + 1}"
        nxt = R5_JOINTS[i + 1][0] if i + 1 < len(R5_JOINTS) else (0.06, 0.0, 0.0)
        robot.link(
            link,
            mass=0.4,
            com=tuple(np.asarray(nxt) / 2),
            geoms=[Geom("sphere", (0.03,), rgba=JOINT_COLOR), segment((0, 0, 0), nxt, 0.022, rgba=ARM_COLOR)],
        )
        robot.joint(
            name,
            "revolute",
            prev,
            link,
            xyz=xyz,
            rpy=rpy,
            axis=axis,
            lower=s.lower[i],
            upper=s.upper[i],
            velocity=s.velocity_limit,
            effort=20.0,
        )
        joints.append(name)
        prev = link
    # flange: the last joint turns about its +X; the gripper builder works along +Z: turn it
    robot.fixed(prev, f"{p}tool0", xyz=(0.06, 0.0, 0.0), rpy=(0.0, np.pi / 2, 0.0))
    grip = None
    ee = f"{p}tool0"
    if s.gripper:
        grip, ee = add_parallel_gripper(robot, f"{p}tool0", p)
        joints.append(grip.joint)
    arm = ArmDescription(joints=tuple(joints[:6]), ee_frame=ee, gripper=grip, elbow_frame=f"{p}link3")
    return Scene(
        name="arx_r5", summary="ARX R5", urdf_text=robot.to_xml(), joints=tuple(joints), arms={s.side: arm}
    )


class ArxR5Backend(HardwareBackend):
    """One ARX R5 arm; see the module docstring."""

    plugin, sdk, extra = "arx-r5", ("arx_r5_sdk",), "arx"

    def __init__(self, settings: ArxR5Settings, ctx: BuildContext | None = None):
        self.scene = r5_scene(settings)
        speeds = np.full(len(self.scene.joints), settings.max_joint_speed)
        if settings.gripper:
            speeds[6] = np.inf  # the gripper runs at its own speed
        super().__init__(settings, ctx, self.scene.description, speeds)
        self.gripper = GripperScale(settings.gripper_open, settings.gripper_closed)
        self.arm: Any = None
        self._gripper_sent: float | None = None
        self.writes = 0

    def _open(self, sdk: ModuleType) -> None:
        s = self.settings
        with self._attempt(f"cannot open the arm on {s.can_port}"):
            self.arm = sdk.SingleArm(
                {"can_port": s.can_port, "type": s.sdk_type, "num_joints": 7, "dt": 1.0 / self.rate_hz}
            )

    def read(self) -> RobotState:
        self._require()
        raw_q = np.asarray(self.arm.get_joint_positions(), float)
        raw_v = np.asarray(self.arm.get_joint_velocities(), float)
        n = len(self._desc.joint_names)
        q, v = np.zeros(n), np.zeros(n)
        q[:6], v[:6] = raw_q[:6], raw_v[:6]
        if self.settings.gripper and len(raw_q) > 6:
            q[6] = self.gripper.to_joint(raw_q[6])
        return RobotState(self._desc.joint_names, q, v, stamp_ns=time.monotonic_ns())

    def _send(self, target: np.ndarray, command: RobotCommand) -> bool:
        self.arm.set_joint_positions([float(x) for x in target[:6]])
        if self.settings.gripper:
            value = round(self.gripper.to_vendor(target[6]), 4)
            if value != self._gripper_sent:
                self.arm.set_catch_pos(value)
                self._gripper_sent = value
        self.writes += 1
        return False

    def _hold(self) -> None:
        self.arm.set_joint_positions([float(x) for x in self.read().position[:6]])

    def _release(self) -> None:
        if self.arm is not None:
            try:
                self.hold()
            finally:
                self.arm = None

    def _counters(self) -> dict[str, Any]:
        return {"writes": self.writes}


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [ArxR5Backend.record(ArxR5Settings, "ARX R5 arm (6 joints + gripper) via arx-r5-sdk over CAN")]
