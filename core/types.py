"""The data model: poses, what the headset sends (XRFrame), what the robot reports and receives.

Units everywhere: metres, radians, seconds; timestamps are integer nanoseconds. Quaternions are
(x, y, z, w), the order the headset sends. Arrays are numpy float64 unless stated otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HAND_JOINT_COUNT = 26
BODY_JOINT_COUNT = 24

#: OpenXR XR_EXT_hand_tracking joint order (the order the headset sends).
HAND_JOINT_NAMES: tuple[str, ...] = (
    "palm", "wrist",
    "thumb_metacarpal", "thumb_proximal", "thumb_distal", "thumb_tip",
    "index_metacarpal", "index_proximal", "index_intermediate", "index_distal", "index_tip",
    "middle_metacarpal", "middle_proximal", "middle_intermediate", "middle_distal", "middle_tip",
    "ring_metacarpal", "ring_proximal", "ring_intermediate", "ring_distal", "ring_tip",
    "little_metacarpal", "little_proximal", "little_intermediate", "little_distal", "little_tip",
)  # fmt: skip

#: PICO body-tracking joint order (BodyTrackerRole).
BODY_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip

#: Hand-joint flag bits (the ``s`` field).
HAND_ORIENTATION_VALID = 0x1
HAND_POSITION_VALID = 0x2
HAND_ORIENTATION_TRACKED = 0x4
HAND_POSITION_TRACKED = 0x8

IDENTITY_POSE7 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------------------------
# rotations (small, dependency-free helpers; quaternions are x, y, z, w)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3x3) of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array(
        [
            [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
            [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
            [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
        ]
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0."""
    t = m[0, 0] + m[1, 1] + m[2, 2]
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def rotation_angle(m: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    c = (np.trace(m) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def axis_angle_matrix(axis: np.ndarray | tuple[float, float, float], angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` rad about ``axis``."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


@dataclass(slots=True)
class Pose:
    """A rigid pose: ``position`` in metres (3,), ``quaternion`` unit (x, y, z, w) (4,)."""

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    @classmethod
    def from_array(cls, a: np.ndarray) -> Pose:
        """From a 7-vector x, y, z, qx, qy, qz, qw (the headset's pose string order)."""
        a = np.asarray(a, dtype=float)
        return cls(a[:3].copy(), a[3:7].copy())

    @classmethod
    def from_matrix(cls, t: np.ndarray) -> Pose:
        """From a 4x4 homogeneous transform."""
        return cls(np.array(t[:3, 3], dtype=float), matrix_to_quat(t[:3, :3]))

    @classmethod
    def identity(cls) -> Pose:
        return cls()

    def to_array(self) -> np.ndarray:
        return np.concatenate([self.position, self.quaternion])

    @property
    def rotation(self) -> np.ndarray:
        """3x3 rotation matrix."""
        return quat_to_matrix(self.quaternion)

    def to_matrix(self) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = self.rotation
        t[:3, 3] = self.position
        return t

    def inverse(self) -> Pose:
        r = self.rotation.T
        return Pose(-r @ self.position, matrix_to_quat(r))

    def __matmul__(self, other: Pose) -> Pose:
        r = self.rotation
        return Pose(self.position + r @ other.position, matrix_to_quat(r @ other.rotation))


# ----------------------------------------------------------------------------------------------
# what the headset sends


@dataclass(slots=True)
class HeadState:
    """Headset pose (OpenXR frame) and tracking ``status`` as the headset reports it."""

    pose: Pose = field(default_factory=Pose)
    status: int = 0


@dataclass(slots=True)
class ControllerState:
    """One controller: pose, joystick ``axis`` (x, y in -1..1), analog ``grip``/``trigger`` (0..1), buttons.

    ``primary`` is X (left) / A (right), ``secondary`` Y / B.
    """

    pose: Pose = field(default_factory=Pose)
    axis: np.ndarray = field(default_factory=lambda: np.zeros(2))
    axis_click: bool = False
    grip: float = 0.0
    trigger: float = 0.0
    primary: bool = False
    secondary: bool = False
    menu: bool = False


@dataclass(slots=True)
class HandState:
    """26 OpenXR hand joints: ``poses`` (26, 7) x,y,z,qx,qy,qz,qw; ``flags`` (26,) bit mask; ``radii`` (26,) m.

    ``active`` is the headset's isActive (tracking quality high); ``fresh`` is False when the
    headset repeated an old sample (stale hand data); ``updated_ns`` is when the data last changed.
    """

    poses: np.ndarray = field(default_factory=lambda: np.tile(IDENTITY_POSE7, (HAND_JOINT_COUNT, 1)))
    flags: np.ndarray = field(default_factory=lambda: np.zeros(HAND_JOINT_COUNT, dtype=np.int64))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(HAND_JOINT_COUNT))
    active: bool = False
    scale: float = 1.0
    fresh: bool = False
    updated_ns: int = 0

    @property
    def positions(self) -> np.ndarray:
        """(26, 3) joint positions in metres."""
        return self.poses[:, :3]

    def joint_pose(self, index: int) -> Pose:
        return Pose.from_array(self.poses[index])


@dataclass(slots=True)
class BodyState:
    """24 PICO body joints: ``poses`` (24, 7); linear/angular velocity and acceleration (24, 3) each;
    ``timestamps`` (24,) int64 as the headset reports them (unit undocumented)."""

    poses: np.ndarray = field(default_factory=lambda: np.tile(IDENTITY_POSE7, (BODY_JOINT_COUNT, 1)))
    linear_velocity: np.ndarray = field(default_factory=lambda: np.zeros((BODY_JOINT_COUNT, 3)))
    linear_acceleration: np.ndarray = field(default_factory=lambda: np.zeros((BODY_JOINT_COUNT, 3)))
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros((BODY_JOINT_COUNT, 3)))
    angular_acceleration: np.ndarray = field(default_factory=lambda: np.zeros((BODY_JOINT_COUNT, 3)))
    timestamps: np.ndarray = field(default_factory=lambda: np.zeros(BODY_JOINT_COUNT, dtype=np.int64))

    def joint_pose(self, index_or_name: int | str) -> Pose:
        i = BODY_JOINT_NAMES.index(index_or_name) if isinstance(index_or_name, str) else index_or_name
        return Pose.from_array(self.poses[i])


@dataclass(slots=True)
class TrackerState:
    """One PICO motion tracker: pose; ``velocity`` (6,) linear+angular; ``acceleration`` (6,) linear+angular."""

    serial: str
    pose: Pose = field(default_factory=Pose)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(6))


#: ``XRFrame.input_mode`` values (the headset's ``Input`` field).
INPUT_HEAD, INPUT_CONTROLLERS, INPUT_HANDS = 0, 1, 2


@dataclass(slots=True)
class XRFrame:
    """Everything one headset tracking message carries, in the headset's OpenXR frame.

    Sections the headset did not send are None (``head``, ``body``) or have ``present`` flags off.
    ``device_stamp_ns`` is the headset's ``timeStampNs`` (Unix ns), ``predict_time_us`` its
    ``predictTime``; ``recv_ns`` is ``time.monotonic_ns()`` when xrtk received the message: every
    source stamps it from that clock (a test may inject another clock into both the source and the
    loop), since the loop's operator gate ages the frame as ``clock() - recv_ns`` for the watchdog.
    A frame a source has published is never modified again (its arrays are read-only).
    """

    head: HeadState | None = None
    left: ControllerState | None = None
    right: ControllerState | None = None
    left_hand: HandState | None = None
    right_hand: HandState | None = None
    body: BodyState | None = None
    trackers: dict[str, TrackerState] = field(default_factory=dict)
    input_mode: int = INPUT_CONTROLLERS
    app_focus: bool = True
    device_stamp_ns: int = 0
    predict_time_us: float = 0.0
    recv_ns: int = 0
    seq: int = 0
    source: str = ""

    def controller(self, side: str) -> ControllerState | None:
        return self.left if side == "left" else self.right

    def hand(self, side: str) -> HandState | None:
        return self.left_hand if side == "left" else self.right_hand


# ----------------------------------------------------------------------------------------------
# what the robot reports and receives


@dataclass(frozen=True)
class GripperDescription:
    """A gripper driven by one joint: ``open`` and ``closed`` joint positions (rad or m)."""

    joint: str
    open: float
    closed: float


@dataclass(frozen=True)
class ArmDescription:
    """One arm of a robot model: its joints, end-effector frame, optional gripper and elbow frame."""

    joints: tuple[str, ...]
    ee_frame: str
    gripper: GripperDescription | None = None
    elbow_frame: str | None = None


@dataclass(frozen=True)
class MimicJoint:
    """A joint that follows another (a URDF ``<mimic>``): position = ``multiplier * leader + offset``."""

    leader: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class HandDescription:
    """One dexterous hand of a robot, as the ``hand`` control mode needs it.

    ``joints`` are the hand's joints (mimic followers among them are derived, not solved);
    ``fingertips`` its fingertip links in finger order and ``fingers`` the human finger of each
    (thumb, index, ...; empty = guessed from the hand's geometry); ``wrist_frame`` the link that
    corresponds to the human wrist, ``wrist_offset`` the human wrist in that frame (m);
    ``rotation`` the 3x3 from OpenXR hand-local axes to wrist-frame axes (None = guessed); ``urdf``
    the hand's own model (None = the robot's ``urdf``).
    """

    joints: tuple[str, ...]
    fingertips: tuple[str, ...] = ()
    wrist_frame: str = ""
    fingers: tuple[str, ...] = ()
    wrist_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[tuple[float, float, float], ...] | None = None
    urdf: str | None = None


@dataclass(frozen=True)
class RobotDescription:
    """What control modes need to know about a robot, before it connects.

    ``urdf`` is a kinematic model (URDF path) of the whole robot whose joint names match
    ``joint_names``; ``arms`` maps a side ("left", "right", ...) to its arm; ``head`` holds the
    (yaw, pitch) joint names of an active head; ``base`` is True for a velocity-driven mobile base;
    ``hands`` maps a side to its dexterous hand. ``mimic`` maps each follower joint of the URDF
    (not in ``joint_names``: never commanded) to the joint it follows; every forward kinematics of
    this robot (:mod:`xrtk.kinematics`) moves the followers with their leaders. ``home`` is the
    rest position per joint (joints not named: 0); ``cameras`` names the cameras the robot carries.
    Limits are arrays over ``joint_names`` (rad, rad/s).
    """

    name: str
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray
    urdf: str | None = None
    arms: dict[str, ArmDescription] = field(default_factory=dict)
    head: tuple[str, str] | None = None
    base: bool = False
    hands: dict[str, HandDescription] = field(default_factory=dict)
    mimic: dict[str, MimicJoint] = field(default_factory=dict)
    home: dict[str, float] = field(default_factory=dict)
    cameras: tuple[str, ...] = ()

    def index(self, joint: str) -> int:
        try:
            return self.joint_names.index(joint)
        except ValueError:
            msg = f"robot {self.name!r} has no joint {joint!r}; it has: {', '.join(self.joint_names)}"
            raise KeyError(msg) from None

    def indices(self, joints: tuple[str, ...] | list[str]) -> np.ndarray:
        return np.array([self.index(j) for j in joints], dtype=np.intp)

    def home_position(self) -> np.ndarray:
        """``home`` as a vector over ``joint_names`` (0 for a joint it does not name)."""
        return np.array([self.home.get(j, 0.0) for j in self.joint_names])


@dataclass(slots=True)
class RobotState:
    """Measured robot state: joint ``position`` (rad or m) and ``velocity`` over ``joint_names``.

    ``base_velocity`` is (vx, vy, wz) in m/s and rad/s for a mobile base; ``stamp_ns`` is
    ``time.monotonic_ns()`` of the reading.
    """

    joint_names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    stamp_ns: int = 0
    effort: np.ndarray | None = None
    base_pose: np.ndarray | None = None
    base_velocity: np.ndarray | None = None


@dataclass(slots=True)
class RobotCommand:
    """Joint position targets over ``joint_names``; NaN means "no new target, keep the previous one".

    ``base_velocity`` (vx, vy, wz) in m/s, rad/s, or None for no base command. ``hold`` asks the
    backend to hold its current position whatever the targets say.
    """

    joint_names: tuple[str, ...]
    position: np.ndarray
    base_velocity: np.ndarray | None = None
    hold: bool = False

    @classmethod
    def empty(cls, joint_names: tuple[str, ...]) -> RobotCommand:
        return cls(joint_names, np.full(len(joint_names), np.nan))

    def clear(self) -> None:
        self.position.fill(np.nan)
        self.base_velocity = None
        self.hold = False
