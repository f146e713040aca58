"""Robot backend ``r1-lite``: the Galaxea R1-Lite mobile manipulator through its ROS topics via rosbridge (roslibpy).

``connect()`` opens ``roslibpy.Ros(host, port)`` (``run()``), advertises the command topics and
subscribes to the feedback topics, then waits for the first feedback of every part. Per tick it
publishes ``sensor_msgs/JointState`` targets (rad) for each arm and the torso, gripper targets
(``position`` in the robot's gripper units, mapped linearly from the description's gripper joint:
0 open .. 0.0425 m closed onto ``gripper_open .. gripper_closed``) when they change, and the base
velocity as ``geometry_msgs/TwistStamped`` (or ``Twist``: ``base_msg_type``; linear x, y m/s, angular z
rad/s). ``hold()`` publishes the
measured joints and a zero twist. Topic names default to Galaxea's R1-Lite interface
(``/motion_target/...`` commands, ``/hdas/feedback_...`` feedback); check them against your
robot's ``rostopic list`` and set them in the pipeline. The arms' kinematic model is the robot's own
URDF (``urdf``, with ``*_ee_frame``) when given; without it the description has no arms (no IK).
``pip install "xrtk[r1lite]"``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal

import numpy as np

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext
from xrtk.kinematics import kinematic_urdf, mimic_joints
from xrtk.robots.hardware import GripperScale, HardwareBackend
from xrtk.robots.models.parts import GRIPPER_STROKE
from xrtk.robots.targets import finite_twist
from xrtk.settings import setting
from xrtk.types import ArmDescription, GripperDescription, RobotCommand, RobotDescription, RobotState

JOINT_STATE = "sensor_msgs/JointState"


@dataclass
class R1LiteTopics:
    """ROS topic names (rosbridge)."""

    arm_left_cmd: str = "/motion_target/target_joint_state_arm_left"
    arm_right_cmd: str = "/motion_target/target_joint_state_arm_right"
    gripper_left_cmd: str = "/motion_target/target_position_gripper_left"
    gripper_right_cmd: str = "/motion_target/target_position_gripper_right"
    torso_cmd: str = "/motion_target/target_joint_state_torso"
    base_cmd: str = "/motion_target/target_speed_chassis"
    arm_left_feedback: str = "/hdas/feedback_arm_left"
    arm_right_feedback: str = "/hdas/feedback_arm_right"
    gripper_left_feedback: str = "/hdas/feedback_gripper_left"
    gripper_right_feedback: str = "/hdas/feedback_gripper_right"
    torso_feedback: str = "/hdas/feedback_torso"


@dataclass
class R1LiteSettings:
    """The R1-Lite behind a rosbridge server. Angles in rad, speeds m/s and rad/s."""

    host: str = setting("localhost", "rosbridge host")
    port: int = setting(9090, "rosbridge port", min=1, max=65535)
    arm_joints: int = setting(6, "joints per arm", min=1)
    torso_joints: int = setting(3, "torso joints (0: do not command the torso)", min=0)
    grippers: bool = setting(True, "command the two grippers")
    gripper_open: float = setting(100.0, "gripper command for open (robot units)")
    gripper_closed: float = setting(0.0, "gripper command for closed (robot units)")
    joint_limit: float = setting(2.8, "symmetric joint limit for arms and torso (rad)", min=0.0)
    velocity_limit: float = setting(2.0, "joint velocity limit (rad/s)", min=0.0)
    max_joint_speed: float = setting(1.0, "the adapter's own per-tick step limit (rad/s)", min=0.0)
    max_base_speed: tuple[float, float, float] = setting(
        (0.5, 0.5, 1.0), "base speed limits (vx, vy m/s, wz rad/s)"
    )
    urdf: str = setting("", "the robot's URDF (joint names as below) for the arm IK")
    left_ee_frame: str = setting("", "left end-effector frame in the URDF")
    right_ee_frame: str = setting("", "right end-effector frame in the URDF")
    feedback_timeout_s: float = setting(3.0, "wait this long for first feedback", min=0.0)
    base_msg_type: Literal["geometry_msgs/TwistStamped", "geometry_msgs/Twist"] = setting(
        "geometry_msgs/TwistStamped", "message type of the base command topic"
    )
    topics: R1LiteTopics = setting(
        doc="ROS topic names: check them against the robot's rostopic list", factory=R1LiteTopics
    )


def _joint_state(names: list[str], position: np.ndarray) -> dict:
    return {"name": list(names), "position": [float(x) for x in position], "velocity": [], "effort": []}


class R1LiteBackend(HardwareBackend):
    """The R1-Lite through rosbridge; see the module docstring."""

    plugin, sdk, extra = "r1-lite", ("roslibpy",), "r1lite"

    def __init__(self, settings: R1LiteSettings, ctx: BuildContext | None = None):
        self.parts = _parts(settings)
        desc = _description(settings, self.parts)
        speeds = np.array([np.inf if "gripper" in j else settings.max_joint_speed for j in desc.joint_names])
        super().__init__(settings, ctx, desc, speeds)
        self.gripper = GripperScale(settings.gripper_open, settings.gripper_closed)
        self._index = {part: desc.indices(js) for part, js in self.parts.items()}
        self.ros: Any = None
        self.pub: dict[str, Any] = {}
        self.sub: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._q = np.zeros(len(desc.joint_names))
        self._v = np.zeros(len(desc.joint_names))
        self._seen: set[str] = set()
        self._gripper_sent: dict[str, float] = {}
        self.published = 0
        self.base_clamps = 0

    # -- lifecycle -------------------------------------------------------------------------------
    def _open(self, roslibpy: ModuleType) -> None:
        s, t = self.settings, self.settings.topics
        where = f"cannot reach rosbridge at ws://{s.host}:{s.port}"
        self.ros = roslibpy.Ros(host=s.host, port=s.port)
        with self._attempt(where):
            self.ros.run(timeout=s.feedback_timeout_s)
        if not self.ros.is_connected:
            raise DeviceError(f"r1-lite: {where}")
        for part in self.parts:
            pub = roslibpy.Topic(self.ros, getattr(t, f"{part}_cmd"), JOINT_STATE)
            pub.advertise()
            self.pub[part] = pub
            sub = roslibpy.Topic(self.ros, getattr(t, f"{part}_feedback"), JOINT_STATE)
            sub.subscribe(lambda msg, part=part: self._on_feedback(part, msg))
            self.sub[part] = sub
        self.pub["base"] = roslibpy.Topic(self.ros, t.base_cmd, s.base_msg_type)
        self.pub["base"].advertise()
        self._wait_for_feedback()

    def _wait_for_feedback(self) -> None:
        s, t = self.settings, self.settings.topics
        end = time.monotonic() + s.feedback_timeout_s
        while set(self.parts) - self._seen:
            if time.monotonic() > end:
                missing = sorted(set(self.parts) - self._seen)
                raise DeviceError(
                    f"r1-lite: no feedback within {s.feedback_timeout_s} s on "
                    f"{', '.join(getattr(t, f'{p}_feedback') for p in missing)}"
                )
            time.sleep(0.01)

    def _on_feedback(self, part: str, msg: dict) -> None:
        idx = self._index[part]
        pos = np.asarray(msg.get("position", []), float)
        vel = np.asarray(msg.get("velocity", []) or np.zeros(len(pos)), float)
        if len(pos) < len(idx):
            return  # a partial message: ignore rather than misassign joints
        with self._lock:
            if part.startswith("gripper"):
                self._q[idx] = self.gripper.to_joint(pos[0])
            else:
                self._q[idx] = pos[: len(idx)]
                if len(vel) >= len(idx):
                    self._v[idx] = vel[: len(idx)]
            self._seen.add(part)

    def read(self) -> RobotState:
        with self._lock:
            return RobotState(
                self._desc.joint_names,
                self._q.copy(),
                self._v.copy(),
                stamp_ns=time.monotonic_ns(),
                base_velocity=None,
            )

    def _send(self, target: np.ndarray, command: RobotCommand) -> bool:
        for part, idx in self._index.items():
            names = self.parts[part]
            if part.startswith("gripper"):
                value = round(self.gripper.to_vendor(target[idx][0]), 3)
                if self._gripper_sent.get(part) != value:
                    self.pub[part].publish(_joint_state(names, np.array([value])))
                    self._gripper_sent[part] = value
            else:
                self.pub[part].publish(_joint_state(names, target[idx]))
        self.published += 1
        return self._publish_base(command.base_velocity)

    def _publish_base(self, v: np.ndarray | None) -> bool:
        """Publish the clamped twist (a stop for none or a non-finite one); True when it was non-finite."""
        v, rejected = finite_twist(v)
        lim = np.asarray(self.settings.max_base_speed, float)
        vc = np.clip(v, -lim, lim)
        if not np.array_equal(vc, v):
            self.base_clamps += 1
        twist = {
            "linear": {"x": float(vc[0]), "y": float(vc[1]), "z": 0.0},
            "angular": {"x": 0.0, "y": 0.0, "z": float(vc[2])},
        }
        if self.settings.base_msg_type.endswith("Stamped"):
            twist = {"header": {"frame_id": "base_link"}, "twist": twist}
        self.pub["base"].publish(twist)
        return rejected

    def _hold(self) -> None:
        q = self.read().position
        for part, idx in self._index.items():
            if not part.startswith("gripper"):
                self.pub[part].publish(_joint_state(self.parts[part], q[idx]))
        self._publish_base(None)

    def _release(self) -> None:
        if self.ros is None:
            return
        try:
            if self.ros.is_connected and "base" in self.pub:
                self._publish_base(None)
            for topic in self.sub.values():
                topic.unsubscribe()
            for topic in self.pub.values():
                topic.unadvertise()
        finally:
            self.pub.clear()
            self.sub.clear()
            self.ros.close()  # not terminate(): that stops roslibpy's event loop for the whole process
            self.ros = None

    def _counters(self) -> dict[str, Any]:
        return {"published": self.published, "base_clamps": self.base_clamps}


def _parts(s: R1LiteSettings) -> dict[str, list[str]]:
    """Part (a command / feedback topic pair) -> its joints, in command order."""
    parts = {
        "arm_left": [f"left_arm_joint{i + 1}" for i in range(s.arm_joints)],
        "arm_right": [f"right_arm_joint{i + 1}" for i in range(s.arm_joints)],
    }
    if s.grippers:
        parts["gripper_left"] = ["left_gripper"]
        parts["gripper_right"] = ["right_gripper"]
    if s.torso_joints:
        parts["torso"] = [f"torso_joint{i + 1}" for i in range(s.torso_joints)]
    return parts


def _description(s: R1LiteSettings, parts: dict[str, list[str]]) -> RobotDescription:
    names = tuple(j for part in parts.values() for j in part)
    n = len(names)
    lower, upper = np.full(n, -s.joint_limit), np.full(n, s.joint_limit)
    vel = np.full(n, s.velocity_limit)
    for side in ("left", "right"):
        if s.grippers:
            i = names.index(f"{side}_gripper")
            lower[i], upper[i], vel[i] = 0.0, GRIPPER_STROKE, 0.1
    arms = {}
    if s.urdf:
        for side, frame in (("left", s.left_ee_frame), ("right", s.right_ee_frame)):
            if frame:
                grip = GripperDescription(f"{side}_gripper", 0.0, GRIPPER_STROKE) if s.grippers else None
                arms[side] = ArmDescription(tuple(parts[f"arm_{side}"]), frame, grip)
    mimic = {}
    if s.urdf:  # the description's mimic map is what every FK (safety, IK) follows
        mimic = {f: m for f, m in mimic_joints(kinematic_urdf(s.urdf)).items() if m.leader in names}
    return RobotDescription(
        "r1_lite", names, lower, upper, vel, urdf=s.urdf or None, arms=arms, base=True, mimic=mimic
    )


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        R1LiteBackend.record(
            R1LiteSettings,
            "Galaxea R1-Lite (arms, grippers, torso, omni base) via its ROS topics over rosbridge (roslibpy)",
        )
    ]
