"""Plausibility limits on decoded XR values: what a frame must satisfy before a control mode sees it.

A headset message can be well-formed and still absurd: a grip of 1e300, a position 1e300 m away
(``inf`` once stored as float32 in a dataset), a controller 4 m from where it was 11 ms earlier.
The checks here work on any :class:`~xrtk.types.XRFrame` (no network code), so every XR source can
apply them:

* :class:`PlausibilityLimits`: the configurable limits (the ``limits:`` section of the pico/quest
  sources' settings);
* :func:`problems`: the range checks of one frame, without history: ``[(section, kind), ...]``;
* :class:`PlausibilityChecker`: applies them to the frames of one stream (one headset). A section
  out of range is removed from the frame (``None``, or left out of ``trackers``), so a control mode
  sees "not tracked" rather than a stale or absurd value; a section that moved faster than
  ``max_speed_m_s`` since its last accepted sample is removed the same way; a frame whose
  timestamps do not fit int64 is dropped whole. Each kind is counted (and logged once) in a
  :class:`KindCounter`.

Fixed ranges (defined by the headset's input system, not configurable): grip and trigger in
[0, 1], joystick axes in [-1, 1] (values within ``analog_tolerance`` outside are clipped in);
timestamps (``device_stamp_ns``, body joint stamps) within int64, ``predict_time_us`` such that it
fits int64 in nanoseconds. Section names: ``head``, ``left``, ``right``, ``left_hand``,
``right_hand``, ``body``, ``tracker <serial>`` and ``frame`` (the frame as a whole).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from xrtk import xrframe
from xrtk.settings import setting
from xrtk.types import HAND_POSITION_VALID, XRFrame

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
GRIP_RANGE = (0.0, 1.0)  # grip and trigger
AXIS_RANGE = (-1.0, 1.0)  # joystick x, y
#: the shortest time a speed is computed over (s): samples closer than this may move max_speed * 10 ms
MIN_SPEED_DT_S = 0.01
#: how far the headset's clock may explain a gap our receive clock does not see (s; frames bunched by the network)
CLOCK_SLACK_S = 0.1
PREDICT_US_MAX = INT64_MAX / 1000.0  # predict_time_us * 1000 must fit int64 ns

#: every kind of implausible value (the keys of ``health()["implausible"]``)
KINDS: dict[str, str] = {
    "position": "positions farther than max_radius_m from the tracking origin (section dropped)",
    "speed": "sections that moved faster than max_speed_m_s since their last accepted sample (section dropped)",
    "grip": "grip or trigger outside [0, 1] (controller dropped)",
    "axis": "joystick axes outside [-1, 1] (controller dropped)",
    "hand": "hand scale or joint radius outside its range (hand dropped)",
    "velocity": "body or tracker velocities/accelerations beyond max_rate (section dropped)",
    "timestamp": "timestamps outside int64 (frame dropped; body stamps: body dropped)",
    "number": "numbers outside the ASCII JSON number grammar that Python's float() would take "
    "(non-ASCII digits, spaces, underscores, '+1', '.5'; section dropped)",
}


@dataclass
class PlausibilityLimits:
    """Ranges every decoded XR value must lie in (see the module docstring for the fixed ones)."""

    max_radius_m: float = setting(
        10.0,
        "positions (head, controllers, hand and body joints, trackers) must lie within this "
        "distance of the headset's tracking origin (m)",
        min=0.1,
        max=1000.0,
    )
    max_speed_m_s: float = setting(
        20.0,
        "head, controllers, wrists, pelvis and trackers may move at most this fast between "
        "accepted samples (m/s); a faster jump drops that section until it is reachable again",
        min=0.1,
        max=10000.0,
    )
    max_rate: float = setting(
        1e6,
        "bound on every body/tracker velocity and acceleration component (units undocumented "
        "by PICO; catches absurd values only)",
        min=1.0,
        max=1e30,
    )
    min_hand_scale: float = setting(0.0, "smallest accepted hand scale", min=0.0, max=1.0)
    max_hand_scale: float = setting(10.0, "largest accepted hand scale", min=1.0, max=1000.0)
    max_joint_radius_m: float = setting(
        0.1, "largest accepted hand joint radius (m; 0 is allowed)", min=0.001, max=10.0
    )
    analog_tolerance: float = setting(
        0.001,
        "grip/trigger/axis values at most this far outside their range are clipped into it",
        min=0.0,
        max=0.5,
    )


class KindCounter:
    """Thread-safe counters by kind; the first occurrence of each kind is logged with its detail.

    ``kinds`` maps each kind to what it means (the log line says that); ``quiet`` kinds are logged at
    INFO, the others at WARNING.
    """

    def __init__(
        self,
        kinds: dict[str, str],
        logger: logging.Logger | None = None,
        prefix: str = "",
        quiet: frozenset[str] = frozenset(),
    ):
        self.kinds = kinds
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self.log = logger or logging.getLogger("xrtk.plausibility")
        self.prefix = prefix
        self.quiet = quiet

    def add(self, kind: str, detail: str = "", n: int = 1, exc_info: BaseException | None = None) -> bool:
        """Count ``n`` of ``kind``; returns True when this was the first (logged, with the traceback
        of ``exc_info`` if given)."""
        if n <= 0:
            return False
        with self._lock:
            first = kind not in self.counts
            self.counts[kind] = self.counts.get(kind, 0) + n
        if first:
            self.log.log(
                logging.INFO if kind in self.quiet else logging.WARNING,
                "%s: %s%s (logged once; further ones are only counted)",
                self.prefix,
                self.kinds.get(kind, kind),
                f": {detail}" if detail else "",
                exc_info=exc_info,
            )
        return first

    def get(self, kind: str) -> int:
        return self.counts.get(kind, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self.counts.items()))


def _within(values: np.ndarray, bound: float) -> bool:
    """Every row's Euclidean norm (last axis) at most ``bound``; False for NaN."""
    a = values.reshape(-1, values.shape[-1])
    return bool(np.einsum("ij,ij->i", a, a).max(initial=0.0) <= bound * bound)


def _in(v: float, lo: float, hi: float) -> bool:
    return lo <= v <= hi  # False for NaN


def _controller_kind(c, r: float) -> str:
    if not (_in(c.grip, *GRIP_RANGE) and _in(c.trigger, *GRIP_RANGE)):
        return "grip"
    if not (_in(float(c.axis[0]), *AXIS_RANGE) and _in(float(c.axis[1]), *AXIS_RANGE)):
        return "axis"
    return "" if _within(c.pose.position, r) else "position"


def _hand_kind(h, limits: PlausibilityLimits) -> str:
    if not _within(h.poses[:, :3], limits.max_radius_m):
        return "position"
    radii = np.asarray(h.radii)
    ok_radii = bool(radii.min(initial=0.0) >= 0.0 and radii.max(initial=0.0) <= limits.max_joint_radius_m)
    return "" if ok_radii and _in(h.scale, limits.min_hand_scale, limits.max_hand_scale) else "hand"


def _rates_ok(arrays, bound: float) -> bool:
    return all(bool(np.abs(a).max(initial=0.0) <= bound) for a in arrays)


def problems(frame: XRFrame, limits: PlausibilityLimits) -> list[tuple[str, str]]:
    """Every range violation of ``frame`` as (section, kind); [] for a plausible frame. No history."""
    out: list[tuple[str, str]] = []
    if not (INT64_MIN <= frame.device_stamp_ns <= INT64_MAX and abs(frame.predict_time_us) <= PREDICT_US_MAX):
        out.append(("frame", "timestamp"))
    r = limits.max_radius_m
    if frame.head is not None and not _within(frame.head.pose.position, r):
        out.append(("head", "position"))
    for side, c, h in (("left", frame.left, frame.left_hand), ("right", frame.right, frame.right_hand)):
        kind = "" if c is None else _controller_kind(c, r)
        if kind:
            out.append((side, kind))
        kind = "" if h is None else _hand_kind(h, limits)
        if kind:
            out.append((f"{side}_hand", kind))
    b = frame.body
    if b is not None:
        if not _within(b.poses[:, :3], r):
            out.append(("body", "position"))
        elif not _rates_ok(
            (b.linear_velocity, b.linear_acceleration, b.angular_velocity, b.angular_acceleration),
            limits.max_rate,
        ):
            out.append(("body", "velocity"))
    for sn, t in frame.trackers.items():
        if not _within(t.pose.position, r):
            out.append((f"tracker {sn}", "position"))
        elif not _rates_ok((t.velocity, t.acceleration), limits.max_rate):
            out.append((f"tracker {sn}", "velocity"))
    return out


def _clipped(v: float, lo: float, hi: float, tolerance: float) -> float:
    """``v`` clipped into [lo, hi] when at most ``tolerance`` outside (else unchanged; NaN stays NaN)."""
    if lo <= v <= hi or not (lo - tolerance <= v <= hi + tolerance):
        return v
    return min(max(v, lo), hi)


def clip_analog(frame: XRFrame, tolerance: float) -> None:
    """Clip grip/trigger/axis values at most ``tolerance`` outside their range into it (in a frame
    being built: a clipped axis is a new read-only array, the frame's arrays are never written)."""
    for c in (frame.left, frame.right):
        if c is None:
            continue
        c.grip = _clipped(c.grip, *GRIP_RANGE, tolerance)
        c.trigger = _clipped(c.trigger, *GRIP_RANGE, tolerance)
        x, y = float(c.axis[0]), float(c.axis[1])
        ax = (_clipped(x, *AXIS_RANGE, tolerance), _clipped(y, *AXIS_RANGE, tolerance))
        if ax != (x, y):
            c.axis = xrframe.array(ax, (2,), "controller", "axis")


def reference_points(frame: XRFrame) -> dict[str, list[float]]:
    """The point (x, y, z) of each section whose speed is checked: head, controllers, wrists (when
    their position is valid), pelvis, trackers."""
    pts: dict[str, list[float]] = {}
    if frame.head is not None:
        pts["head"] = frame.head.pose.position.tolist()
    for side, c, h in (("left", frame.left, frame.left_hand), ("right", frame.right, frame.right_hand)):
        if c is not None:
            pts[side] = c.pose.position.tolist()
        if h is not None and int(h.flags[1]) & HAND_POSITION_VALID:
            pts[f"{side}_hand"] = h.poses[1, :3].tolist()
    if frame.body is not None:
        pts["body"] = frame.body.poses[0, :3].tolist()
    for sn, t in frame.trackers.items():
        pts[f"tracker {sn}"] = t.pose.position.tolist()
    return pts


class PlausibilityChecker:
    """The limits applied to the frames of one stream (one headset); keeps the last accepted point
    of each section for the speed check. ``check(frame)`` returns the frame (implausible sections
    removed, analog values clipped) or None when the frame as a whole is implausible.

    The time between two samples is the receive-clock interval (``recv_ns``), lengthened up to
    :data:`CLOCK_SLACK_S` by the headset's own stamps (``device_stamp_ns``) when the network bunched
    the frames, and never shorter than :data:`MIN_SPEED_DT_S`. Frames without a receive time
    (``recv_ns == 0``: tests, files) are not speed-checked.
    """

    def __init__(self, limits: PlausibilityLimits | None = None, counts: KindCounter | None = None):
        self.limits = limits or PlausibilityLimits()
        self.counts = counts if counts is not None else KindCounter(KINDS, prefix="implausible")
        self._last: dict[str, tuple[list[float], int, int]] = {}

    def check(self, frame: XRFrame, in_range: bool = False) -> XRFrame | None:
        """``in_range=True``: the caller has shown that every value is strictly in range (a cheaper
        test on its own arrays: see the xrobotoolkit decoder), so only the speed check runs."""
        if not in_range:
            clip_analog(frame, self.limits.analog_tolerance)
            for section, kind in problems(frame, self.limits):
                if section == "frame":
                    stamps = f"device stamp {frame.device_stamp_ns}, predict {frame.predict_time_us}"
                    self.counts.add(kind, stamps)
                    return None
                xrframe.without(frame, section)
                self.counts.add(kind, section)
        if frame.recv_ns:
            self._check_speed(frame)
        return frame

    def _check_speed(self, frame: XRFrame) -> None:
        recv, dev = frame.recv_ns, frame.device_stamp_ns
        vmax = self.limits.max_speed_m_s
        last_of = self._last
        for section, p in reference_points(frame).items():
            last = last_of.get(section)
            if last is not None:
                q, recv0, dev0 = last
                d = math.dist(p, q)
                dt = (recv - recv0) / 1e9
                if not d <= vmax * max(dt, MIN_SPEED_DT_S):  # the headset's stamps may explain a bunch
                    dt_dev = (dev - dev0) / 1e9 if dev and dev0 else 0.0
                    dt = max(dt, min(dt_dev, dt + CLOCK_SLACK_S), MIN_SPEED_DT_S)
                    if not d <= vmax * dt:
                        xrframe.without(frame, section)
                        self.counts.add("speed", f"{section}: {d:.3g} m in {dt * 1e3:.1f} ms")
                        continue
            last_of[section] = (p, recv, dev)

    def reset(self) -> None:
        """Forget the last accepted samples (a new connection)."""
        self._last.clear()
