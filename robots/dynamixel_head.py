"""Robot backend ``dynamixel-head``: a 2-DoF pan/tilt head on two Dynamixel X-series servos (dynamixel-sdk).

Protocol 2.0, position mode. ``connect()`` opens the port (``PortHandler(port).openPort()``,
``setBaudRate``), and per servo: torque off (address 64 = 0), operating mode 3 = position (address
11), profile velocity (address 112), torque on. Every ``write()`` clamps yaw / pitch to their limits
(rad) and sends both goal positions (address 116, 4 bytes, ticks) in one ``GroupSyncWrite``;
``read()`` gets both present positions (address 132) with one ``GroupSyncRead``. Angles:
``ticks = zero_ticks + sign * angle * 4096 / (2 pi)``. ``close()`` leaves torque on by default (the
head keeps its pose; ``torque_off_on_close`` to let it go limp) and closes the port.
``pip install "xrtk[dynamixel]"``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext
from xrtk.robots.hardware import HardwareBackend
from xrtk.robots.models.parts import add_head
from xrtk.robots.models.scene import CameraSpec, Scene
from xrtk.robots.models.urdf import UrdfRobot
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotState

ADDR_OPERATING_MODE, ADDR_TORQUE_ENABLE, ADDR_PROFILE_VELOCITY = 11, 64, 112
ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION = 116, 132
POSITION_MODE = 3
TICKS_PER_REV = 4096
RAD_PER_TICK = 2 * math.pi / TICKS_PER_REV


@dataclass
class DynamixelHeadSettings:
    """Two Dynamixel X-series servos (yaw, pitch). Angles in rad; positive pitch looks down."""

    port: str = setting("/dev/ttyUSB0", "serial port of the U2D2 / USB adapter")
    baudrate: int = setting(57600, "bus baud rate", min=9600)
    yaw_id: int = setting(1, "servo ID of the yaw (pan) axis", min=0, max=252)
    pitch_id: int = setting(2, "servo ID of the pitch (tilt) axis", min=0, max=252)
    yaw_limits: tuple[float, float] = setting((-1.2, 1.2), "yaw range (rad)")
    pitch_limits: tuple[float, float] = setting((-0.5, 1.0), "pitch range (rad)")
    yaw_sign: int = setting(1, "+1 or -1: servo direction for positive yaw (left)")
    pitch_sign: int = setting(1, "+1 or -1: servo direction for positive pitch (down)")
    yaw_zero_ticks: int = setting(2048, "servo ticks at yaw 0", min=0, max=4095)
    pitch_zero_ticks: int = setting(2048, "servo ticks at pitch 0", min=0, max=4095)
    profile_velocity: int = setting(
        0, "servo profile velocity (0.229 rpm units; 0 = as fast as possible)", min=0, max=32767
    )
    velocity_limit: float = setting(3.0, "joint velocity limit for the safety layer (rad/s)", min=0.0)
    torque_off_on_close: bool = setting(False, "let the head go limp when the run ends")
    mount_xyz: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0),
        "the yaw axis in the robot frame (m), for the kinematic model; in a composite with the ur "
        "arms at the dual_ur5e mounts: [-0.08, 0, 1.22]",
    )

    def __post_init__(self) -> None:
        for name in ("yaw_sign", "pitch_sign"):
            if getattr(self, name) not in (1, -1):
                raise ValueError(f"{name} must be 1 or -1")
        if self.yaw_id == self.pitch_id:
            raise ValueError("yaw_id and pitch_id must differ")
        for name in ("yaw_limits", "pitch_limits"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name}: lower {lo} must be below upper {hi}")


def head_scene(s: DynamixelHeadSettings) -> Scene:
    robot = UrdfRobot("dynamixel_head")
    robot.link("head_base", mass=0.3)
    joints, cams = add_head(robot, "head_base", s.mount_xyz)
    robot.set_limits("head_yaw", *s.yaw_limits, s.velocity_limit)
    robot.set_limits("head_pitch", *s.pitch_limits, s.velocity_limit)
    return Scene(
        name="dynamixel_head",
        summary="pan/tilt head",
        urdf_text=robot.to_xml(),
        joints=joints,
        head=joints,
        cameras=(CameraSpec("head_left", cams[0]), CameraSpec("head_right", cams[1])),
    )


class DynamixelHeadBackend(HardwareBackend):
    """The pan/tilt head; see the module docstring."""

    plugin, sdk, extra = "dynamixel-head", ("dynamixel_sdk",), "dynamixel"

    def __init__(self, settings: DynamixelHeadSettings, ctx: BuildContext | None = None):
        self.scene = head_scene(settings)
        # no step limit here: the servos' profile velocity limits them; NaN / +-inf keep the last goal
        super().__init__(settings, ctx, self.scene.description, np.full(2, np.inf))
        self.port: Any = None
        self.packet: Any = None
        self.dxl: Any = None
        self._reader: Any = None
        self.writes = 0
        self.comm_errors = 0
        self.clamps = 0

    @property
    def _axes(self):
        s = self.settings
        return (
            (s.yaw_id, s.yaw_sign, s.yaw_zero_ticks, s.yaw_limits),
            (s.pitch_id, s.pitch_sign, s.pitch_zero_ticks, s.pitch_limits),
        )

    def _check(self, result: int, error: int, what: str, dxl_id: int) -> None:
        if result != self.dxl.COMM_SUCCESS:
            self.comm_errors += 1
            raise DeviceError(
                f"dynamixel-head: {what} on servo {dxl_id} failed: {self.packet.getTxRxResult(result)}"
            )
        if error:
            self.comm_errors += 1
            raise DeviceError(
                f"dynamixel-head: servo {dxl_id} reported {self.packet.getRxPacketError(error)} on {what}"
            )

    def _open(self, dxl: ModuleType) -> None:
        self.dxl = dxl
        s = self.settings
        port = dxl.PortHandler(s.port)
        if not port.openPort():
            raise DeviceError(f"dynamixel-head: cannot open {s.port}")
        self.port = port
        if not port.setBaudRate(s.baudrate):
            raise DeviceError(f"dynamixel-head: cannot set {s.port} to {s.baudrate} baud")
        self.packet = dxl.PacketHandler(2.0)
        for dxl_id, *_ in self._axes:
            self._configure(dxl_id)
        self._reader = dxl.GroupSyncRead(port, self.packet, ADDR_PRESENT_POSITION, 4)
        for dxl_id, *_ in self._axes:
            self._reader.addParam(dxl_id)

    def _configure(self, dxl_id: int) -> None:
        """Torque off, position mode, profile velocity, torque on (the X series' order)."""
        p, port = self.packet, self.port
        self._check(*p.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 0), "torque off", dxl_id)
        self._check(
            *p.write1ByteTxRx(port, dxl_id, ADDR_OPERATING_MODE, POSITION_MODE), "position mode", dxl_id
        )
        self._check(
            *p.write4ByteTxRx(port, dxl_id, ADDR_PROFILE_VELOCITY, self.settings.profile_velocity),
            "profile velocity",
            dxl_id,
        )
        self._check(*p.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 1), "torque on", dxl_id)

    @staticmethod
    def to_ticks(angle: float, sign: int, zero: int) -> int:
        return round(zero + sign * angle / RAD_PER_TICK)

    @staticmethod
    def to_angle(ticks: int, sign: int, zero: int) -> float:
        if ticks >= 2**31:  # present position is a signed 32-bit value
            ticks -= 2**32
        return sign * (ticks - zero) * RAD_PER_TICK

    def read(self) -> RobotState:
        self._require()
        result = self._reader.txRxPacket()
        if result != self.dxl.COMM_SUCCESS:
            self.comm_errors += 1
            raise DeviceError(
                f"dynamixel-head: reading positions failed: {self.packet.getTxRxResult(result)}"
            )
        q = np.array(
            [
                self.to_angle(self._reader.getData(i, ADDR_PRESENT_POSITION, 4), sign, zero)
                for i, sign, zero, _ in self._axes
            ]
        )
        return RobotState(self._desc.joint_names, q, np.zeros(2), stamp_ns=time.monotonic_ns())

    def _send(self, target: np.ndarray, command: RobotCommand | None = None) -> bool:
        """Both goals in one GroupSyncWrite, each clamped to its limits first (counted)."""
        writer = self.dxl.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
        goal = []
        for (dxl_id, sign, zero, (lo, hi)), angle in zip(self._axes, target):
            clamped = float(np.clip(angle, lo, hi))
            if clamped != angle:
                self.clamps += 1
            goal.append(clamped)
            ticks = int(np.clip(self.to_ticks(clamped, sign, zero), 0, TICKS_PER_REV - 1))
            writer.addParam(dxl_id, list(int(ticks).to_bytes(4, "little")))
        result = writer.txPacket()
        writer.clearParam()
        if result != self.dxl.COMM_SUCCESS:
            self.comm_errors += 1
            raise DeviceError(f"dynamixel-head: goal positions not sent: {self.packet.getTxRxResult(result)}")
        self.limiter.reset(np.array(goal))  # a NaN / +-inf target keeps the goal sent, not the one asked
        self.writes += 1
        return False

    def _hold(self) -> None:
        self._send(self.read().position)

    def _release(self) -> None:
        if self.port is None:
            return
        try:
            if self.settings.torque_off_on_close and self.packet is not None:
                for dxl_id, *_ in self._axes:
                    self.packet.write1ByteTxRx(self.port, dxl_id, ADDR_TORQUE_ENABLE, 0)
        finally:
            self.port.closePort()
            self.port = None
            self._reader = None

    def _counters(self) -> dict[str, Any]:
        return {"writes": self.writes, "limit_clamps": self.clamps, "comm_errors": self.comm_errors}


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        DynamixelHeadBackend.record(
            DynamixelHeadSettings,
            "2-DoF pan/tilt head on two Dynamixel X servos (dynamixel-sdk, protocol 2, position mode)",
        )
    ]
