"""XR source ``synthetic``: a deterministic scripted operator at 90 Hz, no hardware.

Everything is a pure function of the time since ``connect()``: both controllers trace smooth 3-D
Lissajous paths (with gentle wrist rotations), grip is held for ``engaged_s`` of every
``cycle_s`` (so the clutch engages, follows, releases and re-engages), the trigger squeezes, the
head sweeps yaw and pitch, the joysticks push, both hands open and close, and (optionally) the
24-joint body and two elbow motion trackers follow the arms. Poses are in the OpenXR headset
frame, like a real headset's.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from xrtk import xrframe
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, FrameSignal, XRSource
from xrtk.settings import setting
from xrtk.types import (
    BODY_JOINT_COUNT,
    BODY_JOINT_NAMES,
    HAND_JOINT_COUNT,
    IDENTITY_POSE7,
    ControllerState,
    Pose,
    XRFrame,
    axis_angle_matrix,
    matrix_to_quat,
)

# --- a parametric OpenXR hand ------------------------------------------------------------------
# Hand-local frame (right hand, identity wrist orientation): fingers along -Z, back of the hand +Y,
# little finger toward +X, thumb toward -X. Each joint frame's -Z points along its bone, as in OpenXR.
_FINGERS = {
    # name: (metacarpal base offset from wrist (x, y, z), [metacarpal, proximal, intermediate, distal] lengths)
    "index": ((-0.022, 0.0, -0.015), (0.068, 0.040, 0.024, 0.020)),
    "middle": ((-0.004, 0.0, -0.015), (0.066, 0.045, 0.028, 0.022)),
    "ring": ((0.013, -0.002, -0.014), (0.062, 0.042, 0.027, 0.021)),
    "little": ((0.028, -0.005, -0.012), (0.058, 0.033, 0.020, 0.019)),
}
_THUMB = ((-0.025, -0.012, -0.012), (0.045, 0.034, 0.030))  # metacarpal, proximal, distal lengths
_SPLAY = {"index": -0.10, "middle": 0.0, "ring": 0.08, "little": 0.16}  # rad about +Y


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (x, y, z, w); broadcasts over leading axes."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def synthetic_hand(wrist: np.ndarray, curl: float, side: str = "right") -> np.ndarray:
    """26 OpenXR joint poses (26, 7) for a hand with the wrist at 4x4 ``wrist`` and flexion ``curl`` (0 open .. 1 fist).

    Bone lengths are those of an adult hand (index finger ~15 cm from metacarpal base to tip).
    The hand-local shape is cached per curl step of 0.005.
    """
    local = _local_hand(round(float(np.clip(curl, 0.0, 1.0)) * 200) / 200, side)
    out = np.empty((HAND_JOINT_COUNT, 7))
    out[:, :3] = wrist[:3, 3] + local[:, :3] @ wrist[:3, :3].T
    out[:, 3:] = quat_multiply(matrix_to_quat(wrist[:3, :3]), local[:, 3:])
    return out


@functools.lru_cache(maxsize=512)
def _local_hand(curl: float, side: str) -> np.ndarray:
    mirror = np.diag([-1.0, 1.0, 1.0]) if side == "left" else np.eye(3)
    out = np.zeros((HAND_JOINT_COUNT, 7))
    rows: list[
        tuple[np.ndarray, np.ndarray]
    ] = []  # local (position, rotation) in hand frame (right-handed model)
    rows.append((np.zeros(3), np.eye(3)))  # placeholder palm, filled below
    rows.append((np.zeros(3), np.eye(3)))  # wrist
    # thumb: opposes as it curls
    base, lengths = _THUMB
    r = axis_angle_matrix((0, 1, 0), 0.6) @ axis_angle_matrix((0, 0, 1), 0.5 + 0.5 * curl)
    p = np.array(base)
    rows.append((p.copy(), r.copy()))
    for k, length in enumerate(lengths):
        p = p + r @ np.array([0, 0, -length])
        if k < len(lengths) - 1:
            r = r @ axis_angle_matrix((1, 0, 0), -(0.15 + 0.6 * curl))
        rows.append((p.copy(), r.copy()))
    palm = None
    for name, (base, lengths) in _FINGERS.items():
        r = axis_angle_matrix((0, 1, 0), _SPLAY[name] * (1 - 0.6 * curl))
        p = np.array(base)
        rows.append((p.copy(), r.copy()))  # metacarpal
        flex = (0.05 + 1.3 * curl, 0.05 + 1.5 * curl, 0.03 + 0.9 * curl)
        for k, length in enumerate(lengths):
            p = p + r @ np.array([0, 0, -length])
            if k < 3:
                r = r @ axis_angle_matrix((1, 0, 0), -flex[k])
            rows.append((p.copy(), r.copy()))
        if name == "middle":
            meta = rows[-5][0]
            knuckle = rows[-4][0]
            palm = (0.5 * (meta + knuckle), rows[-5][1])
    rows[0] = palm  # type: ignore[assignment]
    for i, (pl, rl) in enumerate(rows):
        out[i, :3] = mirror @ pl
        out[i, 3:] = matrix_to_quat(mirror @ rl @ mirror)
    out.flags.writeable = False
    return out


@dataclass
class SyntheticSettings:
    """The scripted operator. Distances in metres, times in seconds, rates in Hz."""

    rate_hz: float = setting(90.0, "frame rate of the simulated headset", min=1.0)
    cycle_s: float = setting(12.0, "length of one grip cycle", min=1.0)
    engage_at_s: float = setting(1.0, "grip pressed this long into each cycle", min=0.0)
    engaged_s: float = setting(9.0, "how long grip stays held in each cycle", min=0.0)
    amplitude: tuple[float, float, float] = setting(
        (0.08, 0.06, 0.08), "controller path amplitude (x, y, z in the headset frame)"
    )
    frequency_hz: tuple[float, float, float] = setting(
        (0.20, 0.27, 0.16), "controller path frequencies (x, y, z)"
    )
    rotation_deg: float = setting(12.0, "amplitude of the wrist rotations", min=0.0)
    head_yaw_deg: float = setting(30.0, "head yaw sweep amplitude")
    head_pitch_deg: float = setting(15.0, "head pitch sweep amplitude")
    hands: bool = setting(True, "send both hands (26 joints each)")
    body: bool = setting(True, "send the 24-joint body")
    trackers: bool = setting(True, "send two motion trackers on the elbows")
    input_mode: int = setting(1, "the Input field: 0 head, 1 controllers, 2 hands")
    stop_after_s: float = setting(
        0.0, "stop sending after this long (0 = never): a vanishing headset", min=0.0
    )


LEFT_BASE = np.array([-0.20, -0.35, -0.35])
RIGHT_BASE = np.array([0.20, -0.35, -0.35])
TRACKER_SERIALS = ("PC2310SYNTH00001", "PC2310SYNTH00002")


class SyntheticOperator:
    """The script itself: ``frame_at(t)`` is a pure function of ``t`` (seconds)."""

    def __init__(self, settings: SyntheticSettings):
        self.s = settings

    def grip(self, t: float) -> float:
        s = self.s
        tc = t % s.cycle_s
        a, b = s.engage_at_s, s.engage_at_s + s.engaged_s
        ramp = 0.1
        if tc < a or tc > b + ramp:
            return 0.0
        if tc < a + ramp:
            return (tc - a) / ramp
        if tc <= b:
            return 1.0
        return 1.0 - (tc - b) / ramp

    def controller_pose(self, t: float, side: str) -> np.ndarray:
        s = self.s
        sign = -1.0 if side == "left" else 1.0
        base = LEFT_BASE if side == "left" else RIGHT_BASE
        amp, f = np.array(s.amplitude), np.array(s.frequency_hz)
        phase = np.array([0.0, 0.7, 1.9]) + (0.0 if side == "right" else 0.5)
        offset = amp * np.sin(2 * np.pi * f * t + phase)
        offset[0] *= sign
        rot = math.radians(s.rotation_deg)
        r = axis_angle_matrix((0, 1, 0), sign * rot * math.sin(2 * np.pi * 0.11 * t)) @ axis_angle_matrix(
            (1, 0, 0), rot * math.sin(2 * np.pi * 0.13 * t + 0.4)
        )
        t4 = np.eye(4)
        t4[:3, :3] = r
        t4[:3, 3] = base + offset
        return t4

    def frame_at(self, t: float) -> XRFrame:
        """The operator at ``t`` s: head, both controllers, and (as set) hands, body and trackers."""
        s = self.s
        yaw = math.radians(s.head_yaw_deg) * math.sin(2 * np.pi * 0.1 * t)
        pitch = math.radians(s.head_pitch_deg) * math.sin(2 * np.pi * 0.13 * t)
        head_r = axis_angle_matrix((0, 1, 0), yaw) @ axis_angle_matrix((1, 0, 0), pitch)
        wrists = {side: self.controller_pose(t, side) for side in ("left", "right")}
        parts = {side: self._controller(t, side, wrists[side]) for side in ("left", "right")}
        if s.hands:
            curl = 0.5 - 0.5 * math.cos(2 * np.pi * 0.25 * t)
            for side in ("left", "right"):
                parts[f"{side}_hand"] = xrframe.hand(
                    synthetic_hand(wrists[side], curl, side),
                    np.full(HAND_JOINT_COUNT, 15, dtype=np.int64),
                    np.full(HAND_JOINT_COUNT, 0.008),
                    active=True,
                )
        elbows = {side: self._elbow(wrists[side][:3, 3], side) for side in ("left", "right")}
        if s.body:
            parts["body"] = xrframe.body(self._body_poses(head_r, wrists, elbows))
        trackers = [
            xrframe.tracker(serial, xrframe.pose(elbows[side], (0.0, 0.0, 0.0, 1.0)))
            for serial, side in zip(TRACKER_SERIALS, ("left", "right"))
            if s.trackers
        ]
        return xrframe.frame(
            head=xrframe.head(xrframe.pose((0.0, 0.0, 0.0), matrix_to_quat(head_r)), status=3),
            **parts,
            trackers=trackers,
            input_mode=s.input_mode,
            predict_time_us=t * 1e6,
            source="synthetic",
        )

    def _controller(self, t: float, side: str, pose: np.ndarray) -> ControllerState:
        """One controller at ``t``: pose (4x4 ``pose``), grip, trigger and a pushed joystick."""
        if side == "left":
            axis = (0.8 * math.sin(2 * np.pi * 0.07 * t), 0.8 * math.cos(2 * np.pi * 0.05 * t))
        else:
            axis = (0.6 * math.sin(2 * np.pi * 0.09 * t), 0.0)
        trigger = 0.5 - 0.5 * math.cos(2 * np.pi * 0.3 * t)
        return xrframe.controller(Pose.from_matrix(pose), axis, grip=self.grip(t), trigger=trigger, what=side)

    @staticmethod
    def _shoulder(side: str) -> np.ndarray:
        return np.array([-0.19 if side == "left" else 0.19, -0.25, 0.05])

    def _elbow(self, wrist: np.ndarray, side: str) -> np.ndarray:
        sh = self._shoulder(side)
        mid = 0.5 * (sh + wrist)
        out = np.array([1.0 if side == "right" else -1.0, 0.0, 0.0]) * 0.06
        return mid + out + np.array([0.0, -0.12, 0.03])

    def _body_poses(self, head_r: np.ndarray, wrists: dict, elbows: dict) -> np.ndarray:
        """The 24 body joint poses (24, 7): a standing torso, the head's rotation, the arms to the wrists."""
        poses = np.tile(IDENTITY_POSE7, (BODY_JOINT_COUNT, 1))
        pos = {
            "pelvis": (0.0, -0.75, 0.08),
            "left_hip": (-0.09, -0.8, 0.08),
            "right_hip": (0.09, -0.8, 0.08),
            "spine1": (0.0, -0.65, 0.08),
            "left_knee": (-0.1, -1.2, 0.05),
            "right_knee": (0.1, -1.2, 0.05),
            "spine2": (0.0, -0.52, 0.07),
            "left_ankle": (-0.1, -1.6, 0.08),
            "right_ankle": (0.1, -1.6, 0.08),
            "spine3": (0.0, -0.4, 0.06),
            "left_foot": (-0.1, -1.65, -0.05),
            "right_foot": (0.1, -1.65, -0.05),
            "neck": (0.0, -0.15, 0.05),
            "left_collar": (-0.08, -0.22, 0.05),
            "right_collar": (0.08, -0.22, 0.05),
            "head": (0.0, 0.0, 0.0),
        }
        for i, name in enumerate(BODY_JOINT_NAMES):
            if name in pos:
                poses[i, :3] = pos[name]
        poses[BODY_JOINT_NAMES.index("head"), 3:] = matrix_to_quat(head_r)
        for side in ("left", "right"):
            poses[BODY_JOINT_NAMES.index(f"{side}_shoulder"), :3] = self._shoulder(side)
            poses[BODY_JOINT_NAMES.index(f"{side}_elbow"), :3] = elbows[side]
            wrist = wrists[side]
            poses[BODY_JOINT_NAMES.index(f"{side}_wrist"), :] = np.concatenate(
                [wrist[:3, 3], matrix_to_quat(wrist[:3, :3])]
            )
            hand = wrist[:3, 3] + wrist[:3, :3] @ np.array([0, 0, -0.08])
            poses[BODY_JOINT_NAMES.index(f"{side}_hand"), :] = np.concatenate(
                [hand, matrix_to_quat(wrist[:3, :3])]
            )
        return poses


class SyntheticSource(XRSource):
    """A simulated headset: a thread publishes the scripted operator's frame every 1/``rate_hz`` s.

    Like a real headset source, frames are produced off the control loop and ``latest()`` only
    returns the newest one; ``wait_frame`` wakes the moment the thread publishes one. Frame n carries the operator's pose at t = n / rate_hz (deterministic)
    and ``recv_ns`` = the monotonic time it was published. Not ``live``: the control loop waits for
    the first frame and treats none in ``loop.start_timeout_s`` as an error.
    """

    live = False
    signals_frames = True

    def __init__(self, settings: SyntheticSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.operator = SyntheticOperator(settings)
        self._signal = FrameSignal()
        self._period_ns = int(1e9 / settings.rate_hz)
        self._frame: XRFrame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0

    def connect(self) -> None:
        self._stop.clear()
        self._frame = None
        self._thread = threading.Thread(target=self._run, name="xrtk-synthetic", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic_ns()
        last = (
            int(self.settings.stop_after_s * self.settings.rate_hz)
            if self.settings.stop_after_s > 0
            else None
        )
        n = 0
        while not self._stop.is_set():
            if last is not None and n > last:
                return
            f = self.operator.frame_at(n * self._period_ns / 1e9)
            f.seq = n
            f.recv_ns = time.monotonic_ns()
            f.device_stamp_ns = time.time_ns()
            self._frame = f
            self._signal.publish()
            self.frames += 1
            n += 1
            delay = t0 + n * self._period_ns - time.monotonic_ns()
            if delay < 0:  # fell behind (a loaded machine): skip to the current slot, but never past the last
                skip_to = n + int(-delay // self._period_ns)
                n = skip_to if last is None or n > last else min(skip_to, last)
                delay = t0 + n * self._period_ns - time.monotonic_ns()
            self._stop.wait(max(delay, 0) / 1e9)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def latest(self) -> XRFrame | None:
        return self._frame

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        return self._signal.wait(self.latest, after, timeout_s)

    def health(self) -> dict:
        return {"frames": self.frames, "rate_hz": self.settings.rate_hz}


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin(
            "synthetic",
            SyntheticSource,
            SyntheticSettings,
            "scripted operator (controllers, grip, trigger, head, joysticks, hands, body, trackers) at 90 Hz",
        )
    ]
