"""What one dataset frame holds: robot features, camera features and the raw XR stream.

Robot: ``observation.state`` (measured joint positions), ``observation.velocity`` and ``action``
(the joint targets sent to the robot after the safety layer), float32, named by joint. A robot with
a mobile base appends ``base_vx, base_vy, base_wz`` to state and action.

XR (so a session can be re-targeted later; names outside ``observation.``/``action`` so LeRobot
policies do not take them as inputs): poses are x, y, z, qx, qy, qz, qw in the headset's OpenXR
frame (metres), exactly as the headset sent them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from xrtk.types import (
    BODY_JOINT_COUNT,
    BODY_JOINT_NAMES,
    HAND_JOINT_COUNT,
    HAND_JOINT_NAMES,
    BodyState,
    ControllerState,
    HandState,
    HeadState,
    Pose,
    XRFrame,
)

POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
CONTROLLER_INPUTS = ["axis_x", "axis_y", "axis_click", "grip", "trigger", "primary", "secondary", "menu"]
HAND_STATE = ["active", "fresh", "scale"]
XR_STATUS = ["head", "left", "right", "left_hand", "right_hand", "body", "input_mode", "app_focus", "seq"]
XR_TIME = ["device_stamp_ns", "age_us"]
BASE_NAMES = ["base_vx", "base_vy", "base_wz"]

#: the default per-frame columns every LeRobot dataset has (never supplied as features by writers)
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def _joint_pose_names(joints: tuple[str, ...]) -> list[str]:
    return [f"{j}.{c}" for j in joints for c in POSE_NAMES]


def xr_features(body: bool = True) -> dict[str, dict[str, Any]]:
    """Feature entries for the raw XR stream (info.json ``features`` format)."""
    f: dict[str, dict[str, Any]] = {
        "xr.head.pose": {"dtype": "float32", "shape": [7], "names": POSE_NAMES},
        "xr.left.pose": {"dtype": "float32", "shape": [7], "names": POSE_NAMES},
        "xr.right.pose": {"dtype": "float32", "shape": [7], "names": POSE_NAMES},
        "xr.left.inputs": {"dtype": "float32", "shape": [8], "names": CONTROLLER_INPUTS},
        "xr.right.inputs": {"dtype": "float32", "shape": [8], "names": CONTROLLER_INPUTS},
    }
    for side in ("left", "right"):
        f[f"xr.{side}_hand.joints"] = {"dtype": "float32", "shape": [HAND_JOINT_COUNT * 7],
                                       "names": _joint_pose_names(HAND_JOINT_NAMES)}
        f[f"xr.{side}_hand.flags"] = {"dtype": "int64", "shape": [HAND_JOINT_COUNT], "names": list(HAND_JOINT_NAMES)}
        f[f"xr.{side}_hand.state"] = {"dtype": "float32", "shape": [3], "names": HAND_STATE}
    if body:
        f["xr.body.joints"] = {"dtype": "float32", "shape": [BODY_JOINT_COUNT * 7],
                               "names": _joint_pose_names(BODY_JOINT_NAMES)}
    f["xr.status"] = {"dtype": "int64", "shape": [len(XR_STATUS)], "names": XR_STATUS}
    f["xr.time"] = {"dtype": "int64", "shape": [2], "names": XR_TIME}
    return f


def robot_features(joint_names: tuple[str, ...], base: bool = False) -> dict[str, dict[str, Any]]:
    names = list(joint_names) + (BASE_NAMES if base else [])
    n = len(names)
    return {
        "observation.state": {"dtype": "float32", "shape": [n], "names": names},
        "observation.velocity": {"dtype": "float32", "shape": [n], "names": names},
        "action": {"dtype": "float32", "shape": [n], "names": names},
    }


def video_feature(height: int, width: int, fps: int, codec: str, settings: dict[str, Any]) -> dict[str, Any]:
    info = {
        "video.height": height, "video.width": width, "video.codec": codec, "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False,
    }
    info.update({f"video.{k}": v for k, v in settings.items()})
    return {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"], "info": info}


# ----------------------------------------------------------------------------------------------
# packing (runs in the recorder's packer thread, never in the control loop)

_IDENT = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def _pose(p: Pose | None) -> np.ndarray:
    if p is None:
        return _IDENT
    return np.concatenate([p.position, p.quaternion])


def _inputs(c: ControllerState | None) -> np.ndarray:
    if c is None:
        return np.zeros(8)
    return np.array([c.axis[0], c.axis[1], c.axis_click, c.grip, c.trigger, c.primary, c.secondary, c.menu],
                    dtype=float)


def pack_xr(frame: XRFrame | None, now_ns: int, body: bool = True) -> dict[str, np.ndarray]:
    """The XR features of one frame (None: nothing received yet; all sections absent)."""
    out: dict[str, np.ndarray] = {}
    f = frame
    head = f.head if f else None
    left = f.left if f else None
    right = f.right if f else None
    out["xr.head.pose"] = _pose(head.pose if head else None)
    out["xr.left.pose"] = _pose(left.pose if left else None)
    out["xr.right.pose"] = _pose(right.pose if right else None)
    out["xr.left.inputs"] = _inputs(left)
    out["xr.right.inputs"] = _inputs(right)
    hands = []
    for side in ("left", "right"):
        h: HandState | None = getattr(f, f"{side}_hand") if f else None
        hands.append(h)
        if h is None:
            out[f"xr.{side}_hand.joints"] = np.tile(_IDENT, HAND_JOINT_COUNT)
            out[f"xr.{side}_hand.flags"] = np.zeros(HAND_JOINT_COUNT, dtype=np.int64)
            out[f"xr.{side}_hand.state"] = np.zeros(3)
        else:
            out[f"xr.{side}_hand.joints"] = np.asarray(h.poses).reshape(-1)
            out[f"xr.{side}_hand.flags"] = np.asarray(h.flags, dtype=np.int64)
            out[f"xr.{side}_hand.state"] = np.array([h.active, h.fresh, h.scale], dtype=float)
    b = f.body if f else None
    if body:
        out["xr.body.joints"] = (np.asarray(b.poses).reshape(-1) if b is not None
                                 else np.tile(_IDENT, BODY_JOINT_COUNT))
    out["xr.status"] = np.array([
        head is not None, left is not None, right is not None, hands[0] is not None, hands[1] is not None,
        b is not None, f.input_mode if f else -1, f.app_focus if f else 0, f.seq if f else -1], dtype=np.int64)
    out["xr.time"] = np.array([f.device_stamp_ns if f else 0,
                               (now_ns - f.recv_ns) // 1000 if f else -1], dtype=np.int64)
    return out


def unpack_xr(row: dict[str, Any], recv_ns: int = 0, source: str = "dataset") -> XRFrame | None:
    """An XRFrame from the XR features of one stored frame (the inverse of :func:`pack_xr`)."""
    status = np.asarray(row["xr.status"], dtype=np.int64)
    if status[8] < 0 and not status[:6].any():
        return None

    def pose(key: str) -> Pose:
        a = np.asarray(row[key], dtype=float)
        return Pose(a[:3].copy(), a[3:7].copy())

    def ctrl(side: str) -> ControllerState:
        i = np.asarray(row[f"xr.{side}.inputs"], dtype=float)
        return ControllerState(pose=pose(f"xr.{side}.pose"), axis=i[:2].copy(), axis_click=bool(i[2] > 0.5),
                               grip=float(i[3]), trigger=float(i[4]), primary=bool(i[5] > 0.5),
                               secondary=bool(i[6] > 0.5), menu=bool(i[7] > 0.5))

    def hand(side: str) -> HandState:
        st = np.asarray(row[f"xr.{side}_hand.state"], dtype=float)
        return HandState(poses=np.asarray(row[f"xr.{side}_hand.joints"], dtype=float).reshape(HAND_JOINT_COUNT, 7),
                         flags=np.asarray(row[f"xr.{side}_hand.flags"], dtype=np.int64).copy(),
                         active=bool(st[0] > 0.5), fresh=bool(st[1] > 0.5), scale=float(st[2]))

    frame = XRFrame(
        head=HeadState(pose("xr.head.pose"), status=3) if status[0] else None,
        left=ctrl("left") if status[1] else None,
        right=ctrl("right") if status[2] else None,
        left_hand=hand("left") if status[3] else None,
        right_hand=hand("right") if status[4] else None,
        input_mode=int(status[6]), app_focus=bool(status[7]), seq=int(status[8]),
        device_stamp_ns=int(np.asarray(row["xr.time"])[0]), recv_ns=recv_ns, source=source,
    )
    if status[5] and "xr.body.joints" in row:
        frame.body = BodyState(poses=np.asarray(row["xr.body.joints"], dtype=float).reshape(BODY_JOINT_COUNT, 7))
    return frame
