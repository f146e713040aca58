"""Control mode ``head-gimbal``: a 2-DoF (yaw, pitch) robot head follows the operator's head.

The headset orientation (mapped into the robot world) gives a gaze direction; yaw is its heading
about the world's up axis and pitch its elevation (positive = looking down, like a pitch joint about
+Y), both relative to a neutral pose captured on the first head sample (and again on the
``recenter`` button). Roll is never used: only the gaze direction enters, so tilting the head
sideways moves nothing (the paper drops roll against motion sickness). Then: optional short-horizon prediction (angular rate
times ``prediction_s``, to hide actuator lag), joint limits, first-order smoothing and a velocity
limit. A head orientation that is not a unit quaternion is refused (no target: the head holds;
``rejected``), and the target is clamped into the limits before smoothing, so the filter's state
stays inside them whatever the timestamps make of the prediction. Radians and seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from xrtk.buttons import Button, ButtonClaim
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, ControlMode
from xrtk.plugins.inputs import finite, unit_quaternion
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotState, XRFrame


@dataclass
class HeadGimbalSettings:
    """Yaw/pitch head tracking. Joints default to the robot description's ``head``."""

    yaw_joint: str = setting("", "yaw joint (default: description.head[0])")
    pitch_joint: str = setting("", "pitch joint (default: description.head[1])")
    yaw_sign: float = setting(1.0, "+1: head turns left -> joint positive")
    pitch_sign: float = setting(1.0, "+1: looking down -> joint positive")
    yaw_limit_deg: float | None = setting(None, "extra symmetric limit (deg) inside the joint's")
    pitch_limit_deg: float | None = setting(None, "extra symmetric limit (deg) inside the joint's")
    max_velocity: float | None = setting(None, "rad/s (default: the joints' velocity limits)", min=0.0)
    smoothing_s: float = setting(0.03, "first-order smoothing time constant (s); 0 = off", min=0.0)
    prediction_s: float = setting(0.0, "extrapolate the head this far ahead (s)", min=0.0, max=0.5)
    recenter: Button | None = setting(None, "button that captures a new neutral pose (e.g. right.primary)")


def gaze_angles(r_robot: np.ndarray) -> tuple[float, float]:
    """(yaw, pitch) of a head orientation in the robot world: heading of its forward (+X) axis about
    +Z and its elevation, positive looking down. Roll about the forward axis does not change them."""
    f = r_robot[:, 0].tolist()
    return _heading(f[0], f[1], f[2])


def _heading(fx: float, fy: float, fz: float) -> tuple[float, float]:
    return math.atan2(fy, fx), math.atan2(-fz, math.hypot(fx, fy))


def quaternion_gaze_angles(q: tuple[float, ...]) -> tuple[float, float]:
    """:func:`gaze_angles` of the unit quaternion ``q`` (x, y, z, w): its rotation's first column."""
    x, y, z, w = q
    return _heading(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class HeadGimbalMode(ControlMode):
    """Head yaw/pitch joints from the headset orientation (no roll)."""

    def __init__(self, settings: HeadGimbalSettings, ctx: BuildContext):
        self.s = s = settings
        desc = ctx.description
        if desc is None:
            raise ValueError("head-gimbal needs a robot description")
        head = desc.head or ("", "")
        yaw, pitch = s.yaw_joint or head[0], s.pitch_joint or head[1]
        if not yaw or not pitch:
            raise ValueError(f"robot {desc.name!r} has no head joints; set yaw_joint and pitch_joint")
        self.joints = (yaw, pitch)
        self.idx = desc.indices(self.joints)
        self.mapping = ctx.mapping
        lo, hi = np.array(desc.lower, float)[self.idx], np.array(desc.upper, float)[self.idx]
        for k, lim in enumerate((s.yaw_limit_deg, s.pitch_limit_deg)):
            if lim is not None:
                lo[k], hi[k] = max(lo[k], -math.radians(lim)), min(hi[k], math.radians(lim))
        self.lower, self.upper = lo, hi
        vmax = np.array(desc.velocity_limit, float)[self.idx]
        self.vmax = np.full(2, s.max_velocity) if s.max_velocity is not None else vmax
        self._lo, self._hi, self._vmax = lo.tolist(), hi.tolist(), self.vmax.tolist()  # per-tick floats
        self.neutral: tuple[float, float] | None = None
        self.q: np.ndarray | None = None
        self.filtered: np.ndarray | None = None
        self._last: tuple[float, float, float] | None = None  # (t, yaw, pitch) of the last head sample
        self._button_was = False
        self.recenters = 0
        self.samples = 0
        self.rejected = 0

    @property
    def owned_joints(self) -> tuple[str, ...]:
        return self.joints

    def start(self, state: RobotState) -> None:
        q = state.position[self.idx]
        self.q = q.copy() if finite(q) else None  # nothing to step from yet: the next tick tries again
        self.filtered = None

    def claimed_buttons(self) -> list[ButtonClaim]:
        b = self.s.recenter
        return [] if b is None else [ButtonClaim(b, "recenter", "captures a new neutral head pose")]

    def reset(self) -> None:
        self._last = None

    def update(self, frame: XRFrame | None, state: RobotState, command: RobotCommand, dt: float) -> None:
        if self.q is None:
            self.start(state)
        if frame is None or frame.head is None or self.q is None:
            return
        s = self.s
        quaternion = unit_quaternion(frame.head.pose.quaternion)
        if quaternion is None:
            self.rejected += 1
            return
        yaw, pitch = quaternion_gaze_angles(self.mapping.pose7((0.0, 0.0, 0.0, *quaternion.tolist()))[3:])
        pressed = self.s.recenter is not None and self.s.recenter.pressed(frame)
        if self.neutral is None or (pressed and not self._button_was):
            if self.neutral is not None:
                self.recenters += 1
            self.neutral = (yaw, pitch)
            self._last = None
        self._button_was = pressed
        rel = (s.yaw_sign * _wrap(yaw - self.neutral[0]), s.pitch_sign * (pitch - self.neutral[1]))
        t = frame.recv_ns / 1e9 if frame.recv_ns else None
        target = rel
        if s.prediction_s > 0 and self._last is not None and t is not None and t > self._last[0]:
            t_last, yaw_last, pitch_last = self._last
            h = s.prediction_s / (t - t_last)
            target = (rel[0] + (rel[0] - yaw_last) * h, rel[1] + (rel[1] - pitch_last) * h)
        if t is not None:
            self._last = (t, rel[0], rel[1])
        self.samples += 1
        self._step([min(max(v, lo), hi) for v, lo, hi in zip(target, self._lo, self._hi)], dt)
        command.position[self.idx] = self.q

    def _step(self, target: list[float], dt: float) -> None:
        """Smooth toward ``target`` (first order, ``smoothing_s``) and step ``q`` at most ``vmax dt``."""
        tau = self.s.smoothing_s
        if self.filtered is None or tau <= 0:
            self.filtered = np.array(target)
        else:
            a = 1.0 - math.exp(-dt / tau)
            f = self.filtered.tolist()
            self.filtered = np.array([f[k] + a * (target[k] - f[k]) for k in range(2)])
        assert self.q is not None
        q, f = self.q.tolist(), self.filtered.tolist()
        self.q = np.array([q[k] + min(max(f[k] - q[k], -v * dt), v * dt) for k, v in enumerate(self._vmax)])

    def report(self) -> dict:
        return {
            "samples": self.samples,
            "recenters": self.recenters,
            "rejected": self.rejected,
            "yaw": round(float(self.q[0]), 4) if self.q is not None else None,
            "pitch": round(float(self.q[1]), 4) if self.q is not None else None,
        }


@hookimpl
def xrtk_control_modes() -> list[Plugin]:
    return [
        Plugin(
            "head-gimbal",
            HeadGimbalMode,
            HeadGimbalSettings,
            "2-DoF head (yaw, pitch) follows the headset, no roll; limits, velocity limit, smoothing, prediction",
        )
    ]
