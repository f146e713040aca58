"""What one dataset frame holds: robot features, camera features and the raw XR stream.

Robot: ``observation.state`` (measured joint positions), ``observation.velocity`` and ``action``
(the joint targets sent to the robot after the safety layer), float32, named by joint. A robot with
a mobile base appends ``base_vx, base_vy, base_wz`` to state and action.

XR (so a session can be re-targeted later; names outside ``observation.``/``action`` so LeRobot
policies do not take them as inputs): poses are x, y, z, qx, qy, qz, qw in the headset's OpenXR
frame (metres), exactly as the headset sent them.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from xrtk import xrframe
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
        f[f"xr.{side}_hand.joints"] = {
            "dtype": "float32",
            "shape": [HAND_JOINT_COUNT * 7],
            "names": _joint_pose_names(HAND_JOINT_NAMES),
        }
        f[f"xr.{side}_hand.flags"] = {
            "dtype": "int64",
            "shape": [HAND_JOINT_COUNT],
            "names": list(HAND_JOINT_NAMES),
        }
        f[f"xr.{side}_hand.state"] = {"dtype": "float32", "shape": [3], "names": HAND_STATE}
    if body:
        f["xr.body.joints"] = {
            "dtype": "float32",
            "shape": [BODY_JOINT_COUNT * 7],
            "names": _joint_pose_names(BODY_JOINT_NAMES),
        }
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
        "video.height": height,
        "video.width": width,
        "video.codec": codec,
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": False,
    }
    info.update({f"video.{k}": v for k, v in settings.items()})
    return {
        "dtype": "video",
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
        "info": info,
    }


# ----------------------------------------------------------------------------------------------
# packing (runs in the recorder's packer thread, never in the control loop)
#
# pack_xr never raises, whatever an XRFrame holds: a section (head, a controller, a hand, the body)
# whose values cannot be stored (non-finite, beyond float32, wrong shape, not a number) is stored
# as absent (present flag 0, identity pose / zeros), a scalar that does not fit int64 (timestamps,
# seq) as its "unknown" value; each is named in ``problems``. Plausibility (how far is too far) is
# the XR source's business; the recorder only refuses what cannot be written.

_IDENT = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
_F32_MAX = float(np.finfo(np.float32).max)
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def _floats(value: Any, size: int) -> np.ndarray:
    """``value`` as ``size`` float64 values (finiteness is checked per section, see :func:`_storable`)."""
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size != size:
        raise ValueError(f"{a.size} values, {size} expected")
    return a


def _storable(arrays: list[np.ndarray]) -> bool:
    """Every value finite and within float32 (NaN fails the comparison)."""
    a = np.concatenate(arrays) if len(arrays) > 1 else arrays[0]
    return bool((np.abs(a) <= _F32_MAX).all())


def _int(value: Any) -> int:
    """``value`` as an int within int64 (integral numbers; finite floats are rounded); ValueError otherwise."""
    if isinstance(value, numbers.Integral):
        i = int(value)
    elif isinstance(value, numbers.Real) and math.isfinite(value):
        i = round(float(value))
    else:
        raise ValueError(f"not a number: {type(value).__name__}")
    if not INT64_MIN <= i <= INT64_MAX:
        raise ValueError("beyond int64")
    return i


def _ints(value: Any, size: int) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype == np.int64 and a.size == size:
        return a.reshape(-1)
    items = a.reshape(-1).tolist()
    if len(items) != size:
        raise ValueError(f"{len(items)} values, {size} expected")
    return np.array([_int(v) for v in items], dtype=np.int64)


def _pose(p: Pose) -> np.ndarray:
    return np.concatenate([_floats(p.position, 3), _floats(p.quaternion, 4)])


def _inputs(c: ControllerState) -> np.ndarray:
    return _floats(
        [
            *_floats(c.axis, 2),
            float(c.axis_click),
            float(c.grip),
            float(c.trigger),
            float(c.primary),
            float(c.secondary),
            float(c.menu),
        ],
        8,
    )


def _head(h: HeadState) -> dict[str, np.ndarray]:
    return {"pose": _pose(h.pose)}


def _controller(c: ControllerState) -> dict[str, np.ndarray]:
    return {"pose": _pose(c.pose), "inputs": _inputs(c)}


def _hand(h: HandState) -> dict[str, np.ndarray]:
    return {
        "joints": _floats(h.poses, HAND_JOINT_COUNT * 7),
        "flags": _ints(h.flags, HAND_JOINT_COUNT),
        "state": _floats([float(h.active), float(h.fresh), float(h.scale)], 3),
    }


def _body(b: BodyState) -> dict[str, np.ndarray]:
    return {"joints": _floats(b.poses, BODY_JOINT_COUNT * 7)}


_ABSENT: dict[str, dict[str, np.ndarray]] = {
    "head": {"pose": _IDENT},
    "controller": {"pose": _IDENT, "inputs": np.zeros(8)},
    "hand": {
        "joints": np.tile(_IDENT, HAND_JOINT_COUNT),
        "flags": np.zeros(HAND_JOINT_COUNT, dtype=np.int64),
        "state": np.zeros(3),
    },
    "body": {"joints": np.tile(_IDENT, BODY_JOINT_COUNT)},
}


def _absent_body(b: BodyState) -> dict[str, np.ndarray]:
    return {}


_SECTIONS = (
    ("head", "head", _head),
    ("left", "controller", _controller),
    ("right", "controller", _controller),
    ("left_hand", "hand", _hand),
    ("right_hand", "hand", _hand),
    ("body", "body", _body),
)


def _section(
    frame: Any, name: str, kind: str, pack: Any, problems: list[str]
) -> dict[str, np.ndarray] | None:
    """The arrays of one section (None: absent, or not storable: see ``problems``)."""
    try:
        value = getattr(frame, name, None) if frame is not None else None
        return None if value is None else pack(value)
    except Exception as exc:  # noqa: BLE001 - any content that cannot be stored is stored as absent
        problems.append(f"{name}: {exc}")
        return None


def _floats_of(arrays: dict[str, np.ndarray]) -> list[np.ndarray]:
    return [a for a in arrays.values() if a.dtype == np.float64]


def _scalar(frame: Any, name: str, unknown: Any, problems: list[str]) -> Any:
    try:
        return _int(getattr(frame, name))
    except Exception as exc:  # noqa: BLE001
        problems.append(f"{name}: {exc}")
        return unknown


def pack_xr(
    frame: XRFrame | None, now_ns: int, body: bool = True, problems: list[str] | None = None
) -> dict[str, np.ndarray]:
    """The XR features of one frame (None: nothing received yet; all sections absent). Never raises.

    Values that cannot be stored are stored as absent/unknown (see above) and described in ``problems``.
    """
    problems = [] if problems is None else problems
    f = frame
    packed = {}
    for name, kind, pack in _SECTIONS:
        skip = name == "body" and not body  # not stored: only its present flag
        packed[name] = _section(f, name, kind, _absent_body if skip else pack, problems)
    floats = [a for arrays in packed.values() if arrays is not None for a in _floats_of(arrays)]
    if floats and not _storable(floats):  # one check for the whole frame; per section only if it fails
        for name, arrays in packed.items():
            if arrays is not None and not _storable(_floats_of(arrays)):
                problems.append(f"{name}: values not finite or beyond float32")
                packed[name] = None
    out: dict[str, np.ndarray] = {}
    for name, kind, _ in _SECTIONS:
        if name != "body" or body:
            for key, a in (packed[name] or _ABSENT[kind]).items():
                out[f"xr.{name}.{key}"] = a
    if f is None:
        status_tail = [-1, 0, -1]
        times = [0, -1]
    else:
        status_tail = [
            _scalar(f, "input_mode", -1, problems),
            _scalar(f, "app_focus", 0, problems),
            _scalar(f, "seq", -1, problems),
        ]
        recv = _scalar(f, "recv_ns", None, problems)
        age = (int(now_ns) - recv) // 1000 if recv is not None else -1
        times = [_scalar(f, "device_stamp_ns", 0, problems), age if INT64_MIN <= age <= INT64_MAX else -1]
    present = [packed[name] is not None for name, _, _ in _SECTIONS]
    out["xr.status"] = np.array([*present, *status_tail], dtype=np.int64)
    out["xr.time"] = np.array(times, dtype=np.int64)
    return out


def unpack_xr(row: dict[str, Any], recv_ns: int = 0, source: str = "dataset") -> XRFrame | None:
    """An XRFrame from the XR features of one stored frame (the inverse of :func:`pack_xr`), built with
    :mod:`xrtk.xrframe` (read-only arrays). Hand joint radii are not stored (zeros)."""
    status = np.asarray(row["xr.status"], dtype=np.int64)
    if status[8] < 0 and not status[:6].any():
        return None
    body = None
    if status[5] and "xr.body.joints" in row:
        body = xrframe.body(_reshaped(row["xr.body.joints"], BODY_JOINT_COUNT))
    return xrframe.frame(
        head=xrframe.head(xrframe.pose7(_floats(row["xr.head.pose"], 7), "head"), status=3)
        if status[0]
        else None,
        left=_unpack_controller(row, "left") if status[1] else None,
        right=_unpack_controller(row, "right") if status[2] else None,
        left_hand=_unpack_hand(row, "left") if status[3] else None,
        right_hand=_unpack_hand(row, "right") if status[4] else None,
        body=body,
        input_mode=int(status[6]),
        app_focus=bool(status[7]),
        seq=int(status[8]),
        device_stamp_ns=int(np.asarray(row["xr.time"])[0]),
        recv_ns=recv_ns,
        source=source,
    )


def _reshaped(value: Any, joints: int) -> np.ndarray:
    return np.asarray(value, dtype=np.float64).reshape(joints, 7)


def _unpack_controller(row: dict[str, Any], side: str) -> ControllerState:
    i = _floats(row[f"xr.{side}.inputs"], 8)
    return xrframe.controller(
        xrframe.pose7(_floats(row[f"xr.{side}.pose"], 7), side),
        axis=i[:2],
        axis_click=bool(i[2] > 0.5),
        grip=float(i[3]),
        trigger=float(i[4]),
        primary=bool(i[5] > 0.5),
        secondary=bool(i[6] > 0.5),
        menu=bool(i[7] > 0.5),
        what=side,
    )


def _unpack_hand(row: dict[str, Any], side: str) -> HandState:
    st = _floats(row[f"xr.{side}_hand.state"], 3)
    return xrframe.hand(
        _reshaped(row[f"xr.{side}_hand.joints"], HAND_JOINT_COUNT),
        np.asarray(row[f"xr.{side}_hand.flags"], dtype=np.int64),
        active=bool(st[0] > 0.5),
        fresh=bool(st[1] > 0.5),
        scale=float(st[2]),
        what=f"{side}_hand",
    )
