"""The headset side of the tracking format: an :class:`~xrtk.types.XRFrame` written the way the app writes it.

Used by the loopback headset (:mod:`.emulator`), the benchmark, the built-in replay session and
tests. The text follows spec section 3: LitJson compact output, keys in the app's order, doubles
always with ``.0`` or an exponent, pose strings ``x,y,z,qx,qy,qz,qw`` in C# ``float.ToString("R")``
style (shortest float32 digits, ``E-05`` exponents, ``-0``), and the double-encoded envelope.
"""

from __future__ import annotations

import json
import math

import numpy as np

from xrtk import xrframe
from xrtk.types import BodyState, ControllerState, HandState, TrackerState, XRFrame


def format_r(v: float, single: bool = True) -> str:
    """A number as C# ``ToString("R")`` prints it: shortest round-trip digits (of a float32 when ``single``),
    scientific (``E-05``, ``E+15``) when the decimal exponent is <= -5 or >= 7 (float) / 15 (double)."""
    v = float(v)
    if not math.isfinite(v):
        return "NaN" if math.isnan(v) else ("Infinity" if v > 0 else "-Infinity")
    if v == 0.0:
        return "-0" if math.copysign(1.0, v) < 0 else "0"
    sci = np.format_float_scientific(np.float32(v) if single else v, unique=True, trim="-")
    mant, exp_s = sci.split("e")
    exp = int(exp_s)
    limit = 7 if single else 15
    if exp <= -5 or exp >= limit:
        return f"{mant}E{'-' if exp < 0 else '+'}{abs(exp):02d}"
    neg = mant.startswith("-")
    digits = mant.lstrip("-").replace(".", "")
    if exp >= 0:
        if len(digits) <= exp + 1:
            text = digits + "0" * (exp + 1 - len(digits))
        else:
            text = digits[: exp + 1] + "." + digits[exp + 1 :]
    else:
        text = "0." + "0" * (-exp - 1) + digits
    return ("-" if neg else "") + text


def pose_string(a7: np.ndarray, exact: bool = True) -> str:
    """``x,y,z,qx,qy,qz,qw``; ``exact=False`` writes 9 significant digits (round-trips a float32), ~20x faster."""
    if not exact:
        return ",".join(["%.9g" % x for x in a7])  # noqa: UP031 - the fastest float formatting
    return ",".join(format_r(x) for x in a7)


def _vec(values: np.ndarray, single: bool, exact: bool = True) -> str:
    if not exact:
        return ",".join(["%.17g" % x for x in values])  # noqa: UP031
    return ",".join(format_r(x, single) for x in values)


def _controller(c: ControllerState, ps) -> dict:
    return {
        "axisX": float(c.axis[0]),
        "axisY": float(c.axis[1]),
        "axisClick": bool(c.axis_click),
        "grip": float(c.grip),
        "trigger": float(c.trigger),
        "primaryButton": bool(c.primary),
        "secondaryButton": bool(c.secondary),
        "menuButton": bool(c.menu),
        "pose": ps(c.pose.to_array()),
    }


def _hand(h: HandState, ps, hand_count: int | None) -> dict:
    joints = [
        {"p": ps(h.poses[i]), "s": float(h.flags[i]), "r": float(h.radii[i])} for i in range(h.poses.shape[0])
    ]
    return {
        "isActive": 1 if h.active else 0,
        "count": hand_count if hand_count is not None else len(joints),
        "scale": float(h.scale),
        "HandJointLocations": joints,
    }


def _body(b: BodyState, ps, exact: bool) -> dict:
    va, wva = xrframe.body_to_wire(b)
    return {
        "joints": [
            {
                "p": ps(b.poses[i]),
                "t": int(b.timestamps[i]),
                "va": _vec(va[i], False, exact),
                "wva": _vec(wva[i], False, exact),
            }
            for i in range(b.poses.shape[0])
        ]
    }


def _motion(trackers: dict[str, TrackerState], ps, exact: bool) -> dict:
    joints = [
        {
            "p": ps(t.pose.to_array()),
            "va": _vec(t.velocity, True, exact),
            "wva": _vec(t.acceleration, True, exact),
            "sn": t.serial,
        }
        for t in trackers.values()
    ]
    return {"joints": joints, "len": len(joints)}


def tracking_object(frame: XRFrame, *, hand_count: int | None = None, exact: bool = True) -> dict:
    """The tracking object of spec 3.2 (a dict in the app's key order) for ``frame``.

    Sections that are None / empty in the frame are left out, as when switched off in the app (a
    missing controller of a pair is written as a resting one). ``exact=False`` trades the C#-style
    number text for speed (same values, other digits).
    """

    def ps(a):
        return pose_string(a, exact)

    obj: dict = {"predictTime": float(frame.predict_time_us), "appState": {"focus": bool(frame.app_focus)}}
    if frame.head is not None:
        obj["Head"] = {"pose": ps(frame.head.pose.to_array()), "status": int(frame.head.status)}
    if frame.left is not None or frame.right is not None:
        obj["Controller"] = {
            side: _controller(c if c is not None else ControllerState(), ps)
            for side, c in (("left", frame.left), ("right", frame.right))
        }
    if frame.left_hand is not None or frame.right_hand is not None:
        obj["Hand"] = {
            key: _hand(h, ps, hand_count)
            for key, h in (("leftHand", frame.left_hand), ("rightHand", frame.right_hand))
            if h is not None
        }
    if frame.body is not None:
        obj["Body"] = _body(frame.body, ps, exact)
    if frame.trackers:
        obj["Motion"] = _motion(frame.trackers, ps, exact)
    obj["timeStampNs"] = int(frame.device_stamp_ns)
    obj["Input"] = int(frame.input_mode)
    return obj


def dumps_compact(obj: object) -> str:
    """LitJson-like compact JSON (non-ASCII escaped as \\uXXXX)."""
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def tracking_json(frame: XRFrame, **kw) -> str:
    """The inner tracking JSON text (one line of a headset Data Collection file)."""
    return dumps_compact(tracking_object(frame, **kw))


def envelope(function_name: str, value: str) -> str:
    """The double-encoded ``{"functionName":...,"value":"..."}`` envelope."""
    return dumps_compact({"functionName": function_name, "value": value})


def tracking_payload(frame: XRFrame, **kw) -> bytes:
    """The 0x6D payload a headset sends for ``frame``."""
    return envelope("Tracking", tracking_json(frame, **kw)).encode("ascii")
