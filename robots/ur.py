"""Robot backend ``ur``: Universal Robots UR5 / UR5e arms through ur_rtde, Robotiq grippers, one or two arms.

Each arm (``arms: {left: {...}, right: {...}}``) gets its own RTDE control and receive interface
(``rtde_control.RTDEControlInterface(host, frequency)``, ``rtde_receive.RTDEReceiveInterface``):
every ``write()`` streams ``servoJ(q, speed, acceleration, time=1/rate_hz, lookahead_time, gain)``
with ``q`` in rad after a per-tick step limit (``max_joint_speed``, under the safety layer).
``hold()`` calls ``servoStop``; ``close()`` also ``stopScript`` and disconnects. A Robotiq 2F-85
on the arm is driven through the Robotiq URCap's text protocol on TCP 63352 of the same host
(``SET POS 0..255``, ``GET POS``), where the description's gripper joint (0 open .. 0.0425 m
closed) maps linearly onto 0..255. The kinematic model is the authored UR5e of the ``dual_ur5e``
scene, so sim and real share one IK model. ``head:`` adds the paper's Dynamixel pan/tilt head
(:mod:`xrtk.robots.dynamixel_head`) to the same robot. Install the SDK with ``pip install "xrtk[ur]"``.
"""

from __future__ import annotations

import logging
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.robots.dynamixel_head import DynamixelHeadBackend, DynamixelHeadSettings
from xrtk.robots.hardware import StepLimiter, require
from xrtk.robots.models.parts import GRIPPER_STROKE, UR5E_JOINTS, add_head, add_ur5e, add_ur5e_with_gripper
from xrtk.robots.models.scene import Scene
from xrtk.robots.models.urdf import UrdfRobot
from xrtk.types import ArmDescription, RobotCommand, RobotDescription, RobotState

log = logging.getLogger("xrtk.robots.ur")
Vec3 = tuple[float, float, float]


@dataclass
class URArmSettings:
    """One arm: its controller's address, where it is mounted in the robot frame, its gripper."""

    host: str = field(default="192.168.1.10", metadata={"doc": "IP address of the arm's controller"})
    mount_xyz: Vec3 = field(
        default=(0.0, 0.0, 0.0), metadata={"doc": "arm base position in the robot frame (m)"}
    )
    mount_rpy: Vec3 = field(default=(0.0, 0.0, 0.0), metadata={"doc": "arm base orientation (rad)"})
    gripper: bool = field(
        default=True, metadata={"doc": "a Robotiq 2F-85 driven through the Robotiq URCap socket"}
    )
    gripper_port: int = field(
        default=63352, metadata={"doc": "Robotiq URCap TCP port", "min": 1, "max": 65535}
    )


@dataclass
class URSettings:
    """UR arms via ur_rtde servoJ streaming. Angles in rad, speeds rad/s, accelerations rad/s^2."""

    arms: dict[str, URArmSettings] = field(
        default_factory=lambda: {"right": URArmSettings()},
        metadata={"doc": "side -> arm (one or two: left, right)"},
    )
    speed: float = field(
        default=0.5, metadata={"doc": "servoJ speed argument (rad/s)", "min": 0.0, "max": 3.14}
    )
    acceleration: float = field(
        default=0.5, metadata={"doc": "servoJ acceleration argument (rad/s^2)", "min": 0.0, "max": 40.0}
    )
    lookahead_time: float = field(
        default=0.1, metadata={"doc": "servoJ look-ahead (s): smoother but later", "min": 0.03, "max": 0.2}
    )
    gain: float = field(
        default=300.0, metadata={"doc": "servoJ proportional gain", "min": 100.0, "max": 2000.0}
    )
    max_joint_speed: float = field(
        default=1.0,
        metadata={"doc": "the adapter's own per-tick step limit (rad/s)", "min": 0.0, "max": 3.14},
    )
    rtde_frequency: float = field(
        default=500.0,
        metadata={"doc": "RTDE frequency (Hz): 500 for e-Series, 125 for CB3", "min": 1.0, "max": 500.0},
    )
    gripper_speed: int = field(default=255, metadata={"doc": "Robotiq speed 0..255", "min": 0, "max": 255})
    gripper_force: int = field(default=100, metadata={"doc": "Robotiq force 0..255", "min": 0, "max": 255})
    gripper_poll_ticks: int = field(
        default=10, metadata={"doc": "ask the gripper its position every N ticks", "min": 1}
    )
    head: DynamixelHeadSettings | None = field(
        default=None,
        metadata={
            "doc": "a Dynamixel pan/tilt head on the same robot (the paper's setup): joints head_yaw, head_pitch"
        },
    )
    head_xyz: Vec3 = field(
        default=(-0.08, 0.0, 1.22), metadata={"doc": "head yaw axis in the robot frame (m)"}
    )

    def __post_init__(self) -> None:
        if not self.arms:
            raise ValueError("arms: give at least one arm, e.g. {right: {host: 192.168.1.10}}")


def ur_scene(
    arms: dict[str, URArmSettings],
    head: DynamixelHeadSettings | None = None,
    head_xyz: Vec3 = (-0.08, 0.0, 1.22),
) -> Scene:
    """The kinematic model of the configured arms (UR5e from DH parameters, optional gripper each),
    plus a pan/tilt head when one is configured. With both arms at the ``dual_ur5e`` mounts this is
    that scene's kinematics (same joint and frame names), so its pipeline runs on the real robot."""
    robot = UrdfRobot("ur_arms")
    robot.link("base_link", mass=1.0)
    descs: dict[str, ArmDescription] = {}
    joints: list[str] = []
    for side, a in arms.items():
        if a.gripper:
            descs[side] = add_ur5e_with_gripper(robot, "base_link", side, a.mount_xyz, a.mount_rpy)
        else:
            tool = add_ur5e(robot, "base_link", f"{side}_", a.mount_xyz, a.mount_rpy)
            descs[side] = ArmDescription(
                joints=tuple(f"{side}_{j}" for j in UR5E_JOINTS),
                ee_frame=tool,
                elbow_frame=f"{side}_forearm_link",
            )
        joints.extend(descs[side].joints)
        if descs[side].gripper:
            joints.append(descs[side].gripper.joint)
    head_joints = None
    if head is not None:
        head_joints, _ = add_head(robot, "base_link", head_xyz)
        for j in robot.joints:
            if j.name == "head_yaw":
                j.lower, j.upper, j.velocity = head.yaw_limits[0], head.yaw_limits[1], head.velocity_limit
            elif j.name == "head_pitch":
                j.lower, j.upper, j.velocity = head.pitch_limits[0], head.pitch_limits[1], head.velocity_limit
        joints.extend(head_joints)
    return Scene(
        name="ur_arms",
        summary="UR5e arms",
        urdf_text=robot.to_xml(),
        joints=tuple(joints),
        arms=descs,
        head=head_joints,
    )


class RobotiqURCap:
    """The Robotiq URCap's socket protocol (text lines on TCP 63352): ``SET <VAR> <n>`` -> ``ack``, ``GET <VAR>`` -> ``<VAR> <n>``."""

    def __init__(self, host: str, port: int, timeout: float = 0.5):
        self.host, self.port, self.timeout = host, port, timeout
        self.sock: socket.socket | None = None
        self._buf = b""

    def connect(self) -> None:
        self.sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            finally:
                self.sock = None

    def _line(self) -> str:
        assert self.sock is not None
        while b"\n" not in self._buf:
            chunk = self.sock.recv(1024)
            if not chunk:
                raise DeviceError(f"Robotiq gripper at {self.host}:{self.port} closed the connection")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode("ascii", "replace").strip()

    def set(self, **values: int) -> None:
        """``SET A 1 B 2 ...`` in one line; the gripper answers ``ack``."""
        if self.sock is None:
            raise DeviceError("Robotiq gripper: not connected")
        cmd = "SET " + " ".join(f"{k.upper()} {int(v)}" for k, v in values.items()) + "\n"
        self.sock.sendall(cmd.encode("ascii"))
        reply = self._line()
        if reply != "ack":
            raise DeviceError(f"Robotiq gripper answered {reply!r} to {cmd.strip()!r}")

    def get(self, var: str) -> int:
        if self.sock is None:
            raise DeviceError("Robotiq gripper: not connected")
        self.sock.sendall(f"GET {var.upper()}\n".encode("ascii"))
        reply = self._line().split()
        if len(reply) != 2 or reply[0] != var.upper():
            raise DeviceError(f"Robotiq gripper: unexpected reply {' '.join(reply)!r} to GET {var.upper()}")
        return int(reply[1])

    def activate(self, timeout: float = 5.0) -> None:
        """Activate (``ACT 1``) and wait until the status says active (``STA 3``), as the URCap expects."""
        self.set(act=1)
        self.set(gto=1)
        end = time.monotonic() + timeout
        while self.get("STA") != 3:
            if time.monotonic() > end:
                raise DeviceError(f"Robotiq gripper at {self.host} did not activate within {timeout} s")
            time.sleep(0.05)


def gripper_to_counts(q: float) -> int:
    """Gripper joint (m, 0 open .. GRIPPER_STROKE closed) -> Robotiq position 0 (open) .. 255 (closed)."""
    return round(float(np.clip(q / GRIPPER_STROKE, 0.0, 1.0)) * 255)


def counts_to_gripper(n: int) -> float:
    return float(np.clip(n, 0, 255)) / 255.0 * GRIPPER_STROKE


class _Arm:
    def __init__(self, side: str, s: URArmSettings, idx: np.ndarray, gripper_idx: int | None):
        self.side, self.s, self.idx, self.gripper_idx = side, s, idx, gripper_idx
        self.control: Any = None
        self.receive: Any = None
        self.gripper: RobotiqURCap | None = None
        self.gripper_sent: int | None = None
        self.gripper_pos = 0.0


class URBackend(RobotBackend):
    """One or two UR arms streamed with servoJ; see the module docstring."""

    def __init__(self, settings: URSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.rate_hz = ctx.rate_hz if ctx is not None else 90.0
        self.scene = ur_scene(settings.arms, settings.head, settings.head_xyz)
        self._desc = self.scene.description
        d = self._desc
        self.head = DynamixelHeadBackend(settings.head, ctx) if settings.head is not None else None
        self._head_idx = d.indices(d.head) if d.head else np.zeros(0, dtype=np.intp)
        self.arms = [
            _Arm(
                side,
                a,
                d.indices(d.arms[side].joints),
                d.index(d.arms[side].gripper.joint) if d.arms[side].gripper else None,
            )
            for side, a in settings.arms.items()
        ]
        speeds = np.full(len(d.joint_names), settings.max_joint_speed)
        speeds[self._head_idx] = np.inf  # the head's servos limit themselves (profile velocity)
        for arm in self.arms:
            if arm.gripper_idx is not None:
                speeds[arm.gripper_idx] = np.inf  # the Robotiq runs at its own speed setting
        self.limiter = StepLimiter(speeds, 1.0 / self.rate_hz)
        self.servoing = False
        self.ticks = 0
        self.servo_calls = 0
        self.faults = 0

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def connect(self) -> None:
        rtde_control = require("rtde_control", "ur", "the ur robot backend")
        rtde_receive = require("rtde_receive", "ur", "the ur robot backend")
        s = self.settings
        try:
            for arm in self.arms:
                arm.receive = rtde_receive.RTDEReceiveInterface(arm.s.host, s.rtde_frequency)
                arm.control = rtde_control.RTDEControlInterface(arm.s.host, s.rtde_frequency)
                if arm.s.gripper:
                    arm.gripper = RobotiqURCap(arm.s.host, arm.s.gripper_port)
                    arm.gripper.connect()
                    arm.gripper.activate()
                    arm.gripper.set(spe=s.gripper_speed, **{"for": s.gripper_force})
                    arm.gripper_pos = counts_to_gripper(arm.gripper.get("POS"))
        except DeviceError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise DeviceError(f"ur: cannot connect to {arm.s.host}: {exc}") from exc
        if self.head is not None:
            try:
                self.head.connect()
            except Exception:
                self.close()
                raise
        self.limiter.reset(self.read().position)

    def read(self) -> RobotState:
        n = len(self._desc.joint_names)
        q, qd = np.zeros(n), np.zeros(n)
        for arm in self.arms:
            q[arm.idx] = arm.receive.getActualQ()
            qd[arm.idx] = arm.receive.getActualQd()
            if arm.gripper_idx is not None:
                q[arm.gripper_idx] = arm.gripper_pos
        if self.head is not None:
            q[self._head_idx] = self.head.read().position
        return RobotState(self._desc.joint_names, q, qd, stamp_ns=time.monotonic_ns())

    def write(self, command: RobotCommand) -> None:
        if command.hold:
            self.hold()
            return
        target = np.asarray(command.position, float)
        if not self.servoing:
            self.limiter.reset(
                self.read().position
            )  # resume from where the arms are, not where they were told
        safe = self.limiter(target)
        s, dt = self.settings, 1.0 / self.rate_hz
        for arm in self.arms:
            arm.control.servoJ(
                [float(v) for v in safe[arm.idx]], s.speed, s.acceleration, dt, s.lookahead_time, s.gain
            )
            self.servo_calls += 1
            if arm.gripper is not None and arm.gripper_idx is not None:
                counts = gripper_to_counts(safe[arm.gripper_idx])
                if counts != arm.gripper_sent:
                    arm.gripper.set(pos=counts)
                    arm.gripper_sent = counts
                if self.ticks % s.gripper_poll_ticks == 0:
                    arm.gripper_pos = counts_to_gripper(arm.gripper.get("POS"))
        if self.head is not None:
            self.head.write(RobotCommand(self.head.description.joint_names, safe[self._head_idx]))
        self.servoing = True
        self.ticks += 1

    def hold(self) -> None:
        for arm in self.arms:
            if arm.control is not None:
                try:
                    arm.control.servoStop(10.0)  # decelerate at 10 rad/s^2 and stay there
                except Exception as exc:  # noqa: BLE001
                    self.faults += 1
                    log.error("ur %s: servoStop failed: %s", arm.side, exc)
        if self.head is not None and self.head.port is not None:
            self.head.hold()
        self.servoing = False

    def close(self) -> None:
        for arm in self.arms:
            if arm.control is not None:
                for call in ("servoStop", "stopScript", "disconnect"):
                    try:
                        getattr(arm.control, call)()
                    except Exception as exc:  # noqa: BLE001
                        log.warning("ur %s: %s failed: %s", arm.side, call, exc)
                arm.control = None
            if arm.receive is not None:
                try:
                    arm.receive.disconnect()
                except Exception as exc:  # noqa: BLE001
                    log.warning("ur %s: receive disconnect failed: %s", arm.side, exc)
                arm.receive = None
            if arm.gripper is not None:
                arm.gripper.close()
                arm.gripper = None
        if self.head is not None:
            self.head.close()
        self.servoing = False

    def health(self) -> dict[str, Any]:
        h: dict[str, Any] = {
            "servoj_calls": self.servo_calls,
            "step_clamps": self.limiter.clamps,
            "non_finite_commands": self.limiter.non_finite,
            "faults": self.faults,
        }
        if self.head is not None:
            h["head"] = self.head.health()
        for arm in self.arms:
            if arm.control is not None:
                try:
                    h[f"{arm.side}_program_running"] = bool(arm.control.isProgramRunning())
                except Exception as exc:  # noqa: BLE001 - health never raises
                    log.debug("ur %s: isProgramRunning: %s", arm.side, exc)
        return h


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        Plugin(
            "ur",
            URBackend,
            URSettings,
            "Universal Robots UR5/UR5e via ur_rtde servoJ (one or two arms), Robotiq grippers via the URCap",
            requires=("rtde_control", "rtde_receive"),
            extra="ur",
        )
    ]
