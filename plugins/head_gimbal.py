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
from xrtk.types import RobotCommand, RobotState, XRFrame, quat_to_matrix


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
    f = r_robot[:, 0]
    return math.atan2(f[1], f[0]), math.atan2(-f[2], math.hypot(f[0], f[1]))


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
        yaw, pitch = gaze_angles(self.mapping.orientation(quat_to_matrix(quaternion)))
        pressed = self.s.recenter is not None and self.s.recenter.pressed(frame)
        if self.neutral is None or (pressed and not self._button_was):
            if self.neutral is not None:
                self.recenters += 1
            self.neutral = (yaw, pitch)
            self._last = None
        self._button_was = pressed
        rel = np.array([s.yaw_sign * _wrap(yaw - self.neutral[0]), s.pitch_sign * (pitch - self.neutral[1])])
        t = frame.recv_ns / 1e9 if frame.recv_ns else None
        if s.prediction_s > 0 and self._last is not None and t is not None and t > self._last[0]:
            rate = (rel - np.array(self._last[1:])) / (t - self._last[0])
            target = rel + rate * s.prediction_s
        else:
            target = rel
        if t is not None:
            self._last = (t, float(rel[0]), float(rel[1]))
        self.samples += 1
        target = np.clip(target, self.lower, self.upper)
        if self.filtered is None or s.smoothing_s <= 0:
            self.filtered = target
        else:
            a = 1.0 - math.exp(-dt / s.smoothing_s)
            self.filtered = self.filtered + a * (target - self.filtered)
        step = np.clip(self.filtered - self.q, -self.vmax * dt, self.vmax * dt)
        self.q = self.q + step
        command.position[self.idx] = self.q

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
