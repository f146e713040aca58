"""The JSON schema of ``xrtk xr dump``: one decoded XRFrame per line (documented in docs/xr-protocol.md).

Units: metres, unit quaternions (x, y, z, w) in the headset's OpenXR frame (right-handed, +Y up,
-Z forward), ns timestamps. A pose is ``{"p": [x, y, z], "q": [qx, qy, qz, qw]}``. Sections the
headset did not send (or that were dropped as invalid) are ``null`` / ``{}``.
"""

from __future__ import annotations

from typing import Any

from xrtk.types import HAND_JOINT_NAMES, BodyState, ControllerState, HandState, Pose, TrackerState, XRFrame

SCHEMA_VERSION = 1


def _r(v: float, nd: int = 6) -> float:
    return round(float(v), nd)


def pose_dict(p: Pose) -> dict[str, list[float]]:
    return {"p": [_r(x) for x in p.position], "q": [_r(x) for x in p.quaternion]}


def _rows(a, nd: int = 6) -> list[list[float]]:
    return [[_r(x, nd) for x in row] for row in a]


def _controller(c: ControllerState) -> dict[str, Any]:
    return {
        **pose_dict(c.pose),
        "axis": [_r(c.axis[0], 4), _r(c.axis[1], 4)],
        "axis_click": c.axis_click,
        "grip": _r(c.grip, 4),
        "trigger": _r(c.trigger, 4),
        "primary": c.primary,
        "secondary": c.secondary,
        "menu": c.menu,
    }


def _hand(h: HandState) -> dict[str, Any]:
    return {
        "active": h.active,
        "fresh": h.fresh,
        "updated_ns": h.updated_ns,
        "scale": _r(h.scale, 4),
        "joints": _rows(h.poses),
        "flags": [int(x) for x in h.flags],
        "radii": [_r(x) for x in h.radii],
    }


def _body(b: BodyState) -> dict[str, Any]:
    return {
        "joints": _rows(b.poses),
        "linear_velocity": _rows(b.linear_velocity),
        "linear_acceleration": _rows(b.linear_acceleration),
        "angular_velocity": _rows(b.angular_velocity),
        "angular_acceleration": _rows(b.angular_acceleration),
        "timestamps": [int(x) for x in b.timestamps],
    }


def _tracker(t: TrackerState) -> dict[str, Any]:
    return {
        **pose_dict(t.pose),
        "velocity": [_r(x) for x in t.velocity],
        "acceleration": [_r(x) for x in t.acceleration],
    }


def frame_to_dict(frame: XRFrame, serial: str | None = None) -> dict[str, Any]:
    """One ``xrtk xr dump`` line (schema version 1)."""
    sides = ("left", "right")
    return {
        "schema": SCHEMA_VERSION,
        "source": frame.source,
        "serial": serial,
        "seq": frame.seq,
        "timestamps": {
            "recv_ns": frame.recv_ns,
            "device_ns": frame.device_stamp_ns,
            "predict_time_us": frame.predict_time_us,
        },
        "input_mode": frame.input_mode,
        "app_focus": frame.app_focus,
        "head": None if frame.head is None else {**pose_dict(frame.head.pose), "status": frame.head.status},
        "controllers": {s: None if (c := frame.controller(s)) is None else _controller(c) for s in sides},
        "hands": {s: None if (h := frame.hand(s)) is None else _hand(h) for s in sides},
        "body": None if frame.body is None else _body(frame.body),
        "trackers": {sn: _tracker(t) for sn, t in frame.trackers.items()},
    }


#: order of the 26 rows of ``hands.*.joints`` and of the 24 rows of ``body.joints``
HAND_ROWS = HAND_JOINT_NAMES
