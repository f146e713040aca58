"""Robot ``lerobot-teleop``: the LeRobot robot a teleoperator drives, as the xrtk pipeline sees it.

The teleoperator never talks to the robot itself (LeRobot's loop does: ``get_action()`` goes to
``robot.send_action()``), so the pipeline's robot is a kinematic model of it: the robot's URDF, the
joints named by the LeRobot robot's action features (``shoulder_pan.pos`` -> URDF joint
``shoulder_pan``), the arms (and grippers) the control modes drive. It holds the joint state:

- a command (the tick's targets, after the safety layer) becomes the measured state, as on the
  ``kinematic`` robot (a LeRobot follower reaches its position targets), and is the next action;
- an observation of the real robot (:meth:`LeRobotTeleopRobot.observe`, fed by the teleoperator's
  ``send_feedback``) replaces the measured state, so the IK is seeded from where the robot really
  is; the first one, and one whose arm joints are more than ``observed_jump_rad`` away from the
  last command (a robot that could not follow), re-seed the safety layer and ask for a fresh clutch
  (:class:`xrtk.capabilities.Interruptible`): the robot holds where it is observed.

Values cross to LeRobot in the unit of each feature (:class:`FeatureMap`), the units of LeRobot's
``MotorNormMode``: ``degrees`` (0 = the URDF's zero, as LeRobot's own kinematics reads an SO-101:
``np.deg2rad`` of the position), ``radians``, ``range_0_100`` (a gripper: a joint interval onto
0..100) and ``range_m100_100``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.robots.models.erd import load_urdf
from xrtk.robots.models.scene import Scene
from xrtk.robots.targets import keep_previous_where_not_finite
from xrtk.settings import setting
from xrtk.types import ArmDescription, GripperDescription, RobotCommand, RobotDescription, RobotState

Unit = Literal["degrees", "radians", "range_0_100", "range_m100_100"]

#: ``urdf:`` names a file of the example-robot-data package with this prefix
ROBOT_DATA_PREFIX = "example-robot-data:"


@dataclass
class FeatureSettings:
    """One action feature of the LeRobot robot (``shoulder_pan.pos``): the URDF joint it commands
    and the unit LeRobot counts it in (the motor's ``MotorNormMode``)."""

    joint: str = setting(doc="the URDF joint this feature commands")
    unit: Unit = setting(
        "degrees",
        "degrees or radians (0 = the URDF's zero), range_0_100 or range_m100_100 (range onto the unit's ends)",
    )
    range: tuple[float, float] | None = setting(
        None,
        "range_* units: the joint interval (rad or m) mapped onto the unit's ends (null: the URDF limits)",
    )
    invert: bool = setting(False, "the motor counts the other way round (LeRobot's drive_mode 1)")
    offset: float = setting(0.0, "added after the conversion, in the unit (a zero that is not the URDF's)")

    def __post_init__(self) -> None:
        if self.range is not None and not self.range[0] < self.range[1]:
            raise ValueError(f"range {list(self.range)}: the first end must be below the second")


@dataclass
class GripperSettings:
    """A gripper joint: its open and closed positions (URDF units: rad or m)."""

    joint: str = setting(doc="the gripper's URDF joint (one of the features' joints)")
    open: float = setting(doc="joint position with the trigger released")
    closed: float = setting(doc="joint position with the trigger pulled")


@dataclass
class ArmModelSettings:
    """One arm of the robot, for ``arm-ik``."""

    joints: list[str] = setting(doc="the arm's joints, base to tip (URDF names)")
    ee_frame: str = setting(doc="the end-effector frame (a URDF link)")
    gripper: GripperSettings | None = setting(None, "the arm's gripper (driven by the trigger)")
    elbow_frame: str = setting("", "the elbow link (for an elbow task)")


@dataclass
class LeRobotTeleopSettings:
    """The LeRobot robot a teleoperator drives: its URDF, its action features, its arms."""

    urdf: str = setting(
        doc="the robot's URDF: a path (relative to the pipeline file) or "
        "example-robot-data:<path under its robots/>, e.g. example-robot-data:so_arm_description/urdf/so101.urdf"
    )
    features: dict[str, FeatureSettings] = setting(
        doc="LeRobot action feature (shoulder_pan.pos) -> its URDF joint and unit, in the robot's order"
    )
    arms: dict[str, ArmModelSettings] = setting(doc="arms by side (left, right) for arm-ik", factory=dict)
    home: dict[str, float] = setting(
        doc="joint -> where the robot is assumed to be before any observation (rad or m; default 0)",
        factory=dict,
    )
    velocity_limits: dict[str, float] = setting(
        doc="joint -> velocity limit (rad/s or m/s) replacing the URDF's", factory=dict
    )
    observed_jump_rad: float = setting(
        0.35,
        "an observation whose arm joints are this far from the last command re-seeds the state and "
        "asks for a fresh clutch (rad)",
        min=0.0,
    )

    def __post_init__(self) -> None:
        if not self.features:
            raise ValueError("features: name at least one action feature and its joint")
        joints = [f.joint for f in self.features.values()]
        twice = sorted({j for j in joints if joints.count(j) > 1})
        if twice:
            raise ValueError(f"features: joint(s) {', '.join(twice)} commanded by two features")


@dataclass(frozen=True)
class FeatureMap:
    """LeRobot action values <-> joint positions over the robot's joints, one affine map per
    feature: ``value = scale * q + bias``."""

    names: tuple[str, ...]
    scale: np.ndarray
    bias: np.ndarray

    @classmethod
    def build(cls, features: Mapping[str, FeatureSettings], desc: RobotDescription) -> FeatureMap:
        """The map of ``features`` (in the order of ``desc.joint_names``, which they name)."""
        scale, bias = [], []
        for name, f in features.items():
            i = desc.index(f.joint)
            lo, hi = f.range if f.range is not None else (float(desc.lower[i]), float(desc.upper[i]))
            a, b = _affine(f.unit, lo, hi, f.invert)
            scale.append(a)
            bias.append(b + f.offset)
            if not (math.isfinite(a) and math.isfinite(b)):
                raise ValueError(f"features.{name}: joint {f.joint!r} has no finite range for {f.unit}")
        return cls(tuple(features), np.array(scale), np.array(bias))

    def to_lerobot(self, q: np.ndarray) -> dict[str, float]:
        """The action dict of joint positions ``q`` (python floats, in the features' order)."""
        return dict(zip(self.names, (self.scale * q + self.bias).tolist()))

    def from_lerobot(self, values: Mapping[str, Any]) -> tuple[np.ndarray, list[str]]:
        """Joint positions of the features found in ``values`` (NaN for the others), and the names of
        those whose value was not a finite number (refused: NaN too). Other keys (cameras) are ignored."""
        q = np.full(len(self.names), np.nan)
        bad = []
        for k, name in enumerate(self.names):
            if name not in values:
                continue
            try:
                v = float(values[name])
            except (TypeError, ValueError):
                v = math.nan
            if math.isfinite(v):
                q[k] = (v - self.bias[k]) / self.scale[k]
            else:
                bad.append(name)
        return q, bad


def _affine(unit: str, lo: float, hi: float, invert: bool) -> tuple[float, float]:
    """(scale, bias) of ``unit`` for a joint whose range ``lo..hi`` spans the unit's ends."""
    sign = -1.0 if invert else 1.0
    if unit == "degrees":
        return sign * 180.0 / math.pi, 0.0
    if unit == "radians":
        return sign, 0.0
    span = hi - lo
    if unit == "range_0_100":  # lo -> 0, hi -> 100 (inverted: lo -> 100)
        a = 100.0 / span
        return (a, -a * lo) if not invert else (-a, 100.0 + a * lo)
    a = 200.0 / span  # range_m100_100: lo -> -100, hi -> 100 (inverted: negated)
    return sign * a, sign * (-a * lo - 100.0)


def urdf_text(urdf: str, ctx: BuildContext | None) -> tuple[str, str]:
    """(self-contained URDF text, model name) of the ``urdf`` setting; mesh paths made absolute."""
    if urdf.startswith(ROBOT_DATA_PREFIX):
        rel = urdf[len(ROBOT_DATA_PREFIX) :]
        return load_urdf(rel), Path(rel).stem
    path = ctx.resolve(urdf) if ctx is not None else Path(urdf).expanduser()
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FileNotFoundError(f"urdf: cannot read {path}: {exc}") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"urdf: {path} is not a URDF (XML): {exc}") from None
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn and "://" not in fn and not Path(fn).is_absolute():
            mesh.set("filename", str((path.parent / fn).resolve()))
    return ET.tostring(root, encoding="unicode"), path.stem


def _description(s: LeRobotTeleopSettings, ctx: BuildContext | None) -> RobotDescription:
    text, name = urdf_text(s.urdf, ctx)
    joints = tuple(f.joint for f in s.features.values())
    scene = Scene(name=name, summary="the LeRobot robot a teleoperator drives", urdf_text=text, joints=joints)
    try:
        movable = scene.joint_limits()
    except ET.ParseError as exc:
        raise ValueError(f"urdf: not a URDF (XML): {exc}") from None
    for feature, f in s.features.items():
        if f.joint not in movable:
            raise ValueError(
                f"features.{feature}: {f.joint!r} is no movable joint of {name}; it has: {', '.join(movable)}"
            )
    arms = {}
    for side, a in s.arms.items():
        gripper = (
            None
            if a.gripper is None
            else GripperDescription(a.gripper.joint, a.gripper.open, a.gripper.closed)
        )
        arms[side] = ArmDescription(tuple(a.joints), a.ee_frame, gripper, a.elbow_frame or None)
        named = [*a.joints, *([a.gripper.joint] if a.gripper else [])]
        missing = [j for j in named if j not in joints]
        if missing:
            raise ValueError(f"arms.{side}: joint(s) {', '.join(missing)} are no feature's joint")
    unknown = [j for j in [*s.home, *s.velocity_limits] if j not in joints]
    if unknown:
        raise ValueError(f"home, velocity_limits: joint(s) {', '.join(unknown)} are no feature's joint")
    return dataclasses.replace(
        scene, home=dict(s.home), arms=arms, velocity_limits=dict(s.velocity_limits)
    ).description


class LeRobotTeleopRobot(RobotBackend):
    """The kinematic model of a LeRobot robot behind a teleoperator; see the module docstring."""

    def __init__(self, settings: LeRobotTeleopSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.rate_hz = ctx.rate_hz if ctx is not None else 30.0
        self._desc = _description(settings, ctx)
        self.features = FeatureMap.build(settings.features, self._desc)
        desc = self._desc
        self._arm_idx = desc.indices([j for a in desc.arms.values() for j in a.joints])
        self.q = np.clip(desc.home_position(), desc.lower, desc.upper)
        self.v = np.zeros_like(self.q)
        self.commanded = self.q.copy()  # the last command: the next action
        self._lock = threading.Lock()
        self._interrupted = False
        self.connected = False
        self.writes = 0
        self.holds = 0
        self.non_finite_commands = 0
        self.observations = 0
        self.rejected_values = 0  # observation values that were not finite numbers
        self.reseeds = 0

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def connect(self) -> None:
        self.connected = True

    def close(self) -> None:
        self.connected = False

    def read(self) -> RobotState:
        if not self.connected:
            raise DeviceError("lerobot-teleop: call connect() first")
        with self._lock:
            return RobotState(
                self._desc.joint_names, self.q.copy(), self.v.copy(), stamp_ns=time.monotonic_ns()
            )

    def write(self, command: RobotCommand) -> None:
        with self._lock:
            if command.hold:  # stay where the robot is (observed, or last commanded)
                self.v[:] = 0.0
                self.commanded = self.q.copy()
                self.holds += 1
                return
            target, rejected = keep_previous_where_not_finite(command.position, self.q)
            target = np.clip(target, self._desc.lower, self._desc.upper)
            self.v = (target - self.q) * self.rate_hz
            self.q = target
            self.commanded = target.copy()
            self.non_finite_commands += rejected
            self.writes += 1

    def action(self) -> dict[str, float]:
        """The last command as the LeRobot robot's action (its features, in their units)."""
        with self._lock:
            return self.features.to_lerobot(self.commanded)

    def observe(self, values: Mapping[str, Any]) -> None:
        """Take the LeRobot robot's observation (its ``.pos`` features, in their units) as the measured
        state: joints it names replace the model's; values that are not finite numbers are refused
        (counted) and keep the model's; other keys are ignored."""
        q, bad = self.features.from_lerobot(values)
        with self._lock:
            self.rejected_values += len(bad)
            seen = np.isfinite(q)
            if not seen.any():
                return
            arm = self._arm_idx
            jump = np.abs(np.where(seen, q, self.commanded) - self.commanded)[arm]
            if self.observations == 0 or (len(arm) and float(jump.max()) > self.settings.observed_jump_rad):
                self._interrupted = True
                self.reseeds += 1
            self.q = np.where(seen, np.clip(q, self._desc.lower, self._desc.upper), self.q)
            self.v[:] = 0.0
            self.observations += 1

    def take_interruption(self) -> bool:
        """True once after an observation re-seeded the state (the loop then resets the control
        modes and the safety layer from it: the robot holds where it was seen)."""
        with self._lock:
            out, self._interrupted = self._interrupted, False
            return out

    def health(self) -> dict[str, Any]:
        return {
            "writes": self.writes,
            "holds": self.holds,
            "non_finite_commands": self.non_finite_commands,
            "observations": self.observations,
            "rejected_values": self.rejected_values,
            "reseeds": self.reseeds,
        }


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        Plugin(
            "lerobot-teleop",
            LeRobotTeleopRobot,
            LeRobotTeleopSettings,
            "the LeRobot robot behind the xrtk teleoperator: URDF + action features; commands and "
            "observations are its state",
        )
    ]
