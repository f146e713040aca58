"""Robot backend ``ur``: Universal Robots UR5 / UR5e arms through ur_rtde, Robotiq grippers, one or two arms.

Each arm (``arms: {left: {...}, right: {...}}``) gets its own RTDE control and receive interface
(``rtde_control.RTDEControlInterface(host, frequency)``, ``rtde_receive.RTDEReceiveInterface``).
Each ``write()`` sends ``servoJ(q, speed, acceleration, time=1/rate_hz, lookahead_time, gain)``
with ``q`` in rad after a per-tick step limit (``max_joint_speed``, under the safety layer). With
``servo_rate_hz`` set (500 on e-Series, 125 on CB3) a :class:`xrtk.robots.hardware.ServoStream`
thread streams ``servoJ(..., time=1/servo_rate_hz, ...)`` at that rate instead, interpolated
linearly from one control tick's target to the next over the loop's interval (never past the newest) within
``max_joint_speed``; a loop that sends nothing for ``servo_timeout_s`` gets a ``servoStop``, and an
SDK error in the thread is raised by the next ``write()``. ``hold()`` calls ``servoStop``;
``close()`` ends the thread, then ``servoStop``, ``stopScript`` and disconnects. A Robotiq 2F-85
on the arm is driven through the Robotiq URCap's text protocol on TCP 63352 of the same host
(``SET POS 0..255``, ``GET POS``), where the description's gripper joint (0 open .. 0.0425 m
closed) maps linearly onto 0..255. The kinematic model is the authored UR5e of the ``dual_ur5e``
scene, so sim and real share one IK model; the paper's pan/tilt head is a second backend
(``dynamixel-head``) composed with the arms by the ``composite`` robot (:mod:`xrtk.robots.composite`).
Install the SDK with ``pip install "xrtk[ur]"``.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext
from xrtk.robots.hardware import HardwareBackend, ServoStream
from xrtk.robots.models.parts import GRIPPER_STROKE, UR5E_JOINTS, add_ur5e, add_ur5e_with_gripper
from xrtk.robots.models.scene import Scene
from xrtk.robots.models.urdf import UrdfRobot
from xrtk.settings import setting
from xrtk.types import ArmDescription, RobotCommand, RobotState

log = logging.getLogger("xrtk.robots.ur")
Vec3 = tuple[float, float, float]


@dataclass
class URArmSettings:
    """One arm: its controller's address, where it is mounted in the robot frame, its gripper."""

    host: str = setting("192.168.1.10", "IP address of the arm's controller")
    mount_xyz: Vec3 = setting((0.0, 0.0, 0.0), "arm base position in the robot frame (m)")
    mount_rpy: Vec3 = setting((0.0, 0.0, 0.0), "arm base orientation (rad)")
    gripper: bool = setting(True, "a Robotiq 2F-85 driven through the Robotiq URCap socket")
    gripper_port: int = setting(63352, "Robotiq URCap TCP port", min=1, max=65535)


@dataclass
class URSettings:
    """UR arms via ur_rtde servoJ streaming. Angles in rad, speeds rad/s, accelerations rad/s^2."""

    arms: dict[str, URArmSettings] = setting(
        doc="side -> arm (one or two: left, right)", factory=lambda: {"right": URArmSettings()}
    )
    speed: float = setting(0.5, "servoJ speed argument (rad/s)", min=0.0, max=3.14)
    acceleration: float = setting(0.5, "servoJ acceleration argument (rad/s^2)", min=0.0, max=40.0)
    lookahead_time: float = setting(0.1, "servoJ look-ahead (s): smoother but later", min=0.03, max=0.2)
    gain: float = setting(300.0, "servoJ proportional gain", min=100.0, max=2000.0)
    max_joint_speed: float = setting(1.0, "the adapter's own per-tick step limit (rad/s)", min=0.0, max=3.14)
    rtde_frequency: float = setting(
        500.0, "RTDE frequency (Hz): 500 for e-Series, 125 for CB3", min=1.0, max=500.0
    )
    servo_rate_hz: float = setting(
        0.0,
        "stream servoJ at this rate (Hz) from the adapter's own thread, interpolating between control "
        "ticks (500 for e-Series, 125 for CB3; at most rtde_frequency); 0: one servoJ per write()",
        min=0.0,
        max=500.0,
    )
    servo_timeout_s: float = setting(
        0.1,
        "servoStop when the loop sends no target for this long (at least two control periods)",
        min=0.004,
        max=2.0,
    )
    gripper_speed: int = setting(255, "Robotiq speed 0..255", min=0, max=255)
    gripper_force: int = setting(100, "Robotiq force 0..255", min=0, max=255)
    gripper_poll_ticks: int = setting(10, "ask the gripper its position every N ticks", min=1)

    def __post_init__(self) -> None:
        if not self.arms:
            raise ValueError("arms: give at least one arm, e.g. {right: {host: 192.168.1.10}}")
        if self.servo_rate_hz > self.rtde_frequency:
            raise ValueError(
                f"servo_rate_hz {self.servo_rate_hz:g} is above rtde_frequency {self.rtde_frequency:g}: "
                "the controller takes one servoJ per RTDE cycle"
            )


def ur_scene(arms: dict[str, URArmSettings]) -> Scene:
    """The kinematic model of the configured arms (UR5e from DH parameters, optional gripper each).
    With both arms at the ``dual_ur5e`` mounts, composed with a ``dynamixel-head`` at that scene's
    head, this is that scene's kinematics (same joint and frame names), so its pipeline runs on the
    real robot."""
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
    return Scene(
        name="ur_arms", summary="UR5e arms", urdf_text=robot.to_xml(), joints=tuple(joints), arms=descs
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

    def connect(self, rtde_control: ModuleType, rtde_receive: ModuleType, s: URSettings) -> None:
        self.receive = rtde_receive.RTDEReceiveInterface(self.s.host, s.rtde_frequency)
        self.control = rtde_control.RTDEControlInterface(self.s.host, s.rtde_frequency)
        if self.s.gripper:
            self.gripper = RobotiqURCap(self.s.host, self.s.gripper_port)
            self.gripper.connect()
            self.gripper.activate()
            self.gripper.set(spe=s.gripper_speed, **{"for": s.gripper_force})
            self.gripper_pos = counts_to_gripper(self.gripper.get("POS"))

    def send_gripper(self, q: float, poll: bool) -> None:
        """SET POS only when the target changed; GET POS when ``poll``."""
        assert self.gripper is not None
        counts = gripper_to_counts(q)
        if counts != self.gripper_sent:
            self.gripper.set(pos=counts)
            self.gripper_sent = counts
        if poll:
            self.gripper_pos = counts_to_gripper(self.gripper.get("POS"))

    def release(self) -> None:
        """servoStop, stopScript, disconnect; the receive interface's disconnect; the gripper socket."""
        if self.control is not None:
            for call in ("servoStop", "stopScript", "disconnect"):
                self._quietly(getattr(self.control, call), call)
            self.control = None
        if self.receive is not None:
            self._quietly(self.receive.disconnect, "receive disconnect")
            self.receive = None
        if self.gripper is not None:
            self.gripper.close()
            self.gripper = None

    def _quietly(self, call: Any, what: str) -> None:
        try:
            call()
        except Exception as exc:  # noqa: BLE001 - closing goes on
            log.warning("ur %s: %s failed: %s", self.side, what, exc)


class URBackend(HardwareBackend):
    """One or two UR arms streamed with servoJ; see the module docstring."""

    plugin, sdk, extra = "ur", ("rtde_control", "rtde_receive"), "ur"

    def __init__(
        self,
        settings: URSettings,
        ctx: BuildContext | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], object] = time.sleep,
    ):
        """``clock`` (s) and ``sleep`` pace the servo stream's thread; tests pass a fake pair."""
        self.scene = ur_scene(settings.arms)
        d = self.scene.description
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
        for arm in self.arms:
            if arm.gripper_idx is not None:
                speeds[arm.gripper_idx] = np.inf  # the Robotiq runs at its own speed setting
        super().__init__(settings, ctx, d, speeds)
        self._clock, self._sleep_fn = clock, sleep
        self.stream: ServoStream | None = None
        self.ticks = 0
        self.servo_calls = 0
        self.faults = 0

    def _open(self, rtde_control: ModuleType, rtde_receive: ModuleType) -> None:
        for arm in self.arms:
            with self._attempt(f"cannot connect to {arm.s.host}"):
                arm.connect(rtde_control, rtde_receive, self.settings)
        s = self.settings
        if s.servo_rate_hz > 0:
            self.stream = ServoStream(
                self.plugin,
                self._servo,
                self._servo_stop,
                rate_hz=s.servo_rate_hz,
                period_s=1.0 / self.rate_hz,
                max_speed=self.limiter.max_step * self.rate_hz,
                timeout_s=max(s.servo_timeout_s, 2.0 / self.rate_hz),
                clock=self._clock,
                sleep=self._sleep_fn,
            )
            self.stream.start()

    def write(self, command: RobotCommand) -> None:
        if self.stream is not None:
            self.stream.check()  # an SDK error in the stream thread surfaces here
            if self.holding and not command.hold:  # resuming: the first segment starts where the arms are
                self.stream.start_from(self.read().position)
        super().write(command)

    def _sdk(self) -> contextlib.AbstractContextManager[Any]:
        """Held around SDK calls from the loop's thread while the stream thread may be calling too."""
        return self.stream.lock if self.stream is not None else contextlib.nullcontext()

    def _servo(self, q: np.ndarray, time_s: float | None = None) -> None:
        """One servoJ per arm toward ``q`` (the whole joint vector)."""
        s = self.settings
        dt = time_s if time_s is not None else 1.0 / s.servo_rate_hz
        for arm in self.arms:
            arm.control.servoJ(
                [float(v) for v in q[arm.idx]], s.speed, s.acceleration, dt, s.lookahead_time, s.gain
            )
            self.servo_calls += 1

    def read(self) -> RobotState:
        self._require()
        n = len(self._desc.joint_names)
        q, qd = np.zeros(n), np.zeros(n)
        for arm in self.arms:
            q[arm.idx] = arm.receive.getActualQ()
            qd[arm.idx] = arm.receive.getActualQd()
            if arm.gripper_idx is not None:
                q[arm.gripper_idx] = arm.gripper_pos
        return RobotState(self._desc.joint_names, q, qd, stamp_ns=time.monotonic_ns())

    def _send(self, target: np.ndarray, command: RobotCommand) -> bool:
        s = self.settings
        poll = self.ticks % s.gripper_poll_ticks == 0
        if self.stream is not None:
            self.stream.target(target)
        else:
            self._servo(target, 1.0 / self.rate_hz)
        for arm in self.arms:
            if arm.gripper is not None and arm.gripper_idx is not None:
                arm.send_gripper(target[arm.gripper_idx], poll)
        self.ticks += 1
        return False

    def _hold(self) -> None:
        with self._sdk():
            if self.stream is not None:
                self.stream.stop()  # under the lock: no servoJ after the servoStop below
            self._servo_stop()

    def _servo_stop(self) -> None:
        for arm in self.arms:
            try:
                arm.control.servoStop(10.0)  # decelerate at 10 rad/s^2 and stay there
            except Exception as exc:  # noqa: BLE001 - the other arm still has to stop
                self.faults += 1
                log.error("ur %s: servoStop failed: %s", arm.side, exc)

    def _release(self) -> None:
        if self.stream is not None:
            self.stream.close()  # the thread ends before the arms are stopped and disconnected
        for arm in self.arms:
            arm.release()

    def _counters(self) -> dict[str, Any]:
        h: dict[str, Any] = {"servoj_calls": self.servo_calls, "faults": self.faults}
        st = self.stream
        if st is not None:
            h.update(servo_rate_hz=1.0 / st.dt, servo_late=st.late, servo_stale_stops=st.stale_stops)
            if st.error is not None:
                h["servo_error"] = str(st.error)
        with self._sdk():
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
        URBackend.record(
            URSettings,
            "Universal Robots UR5/UR5e via ur_rtde servoJ (one or two arms), Robotiq grippers via the URCap",
        )
    ]
