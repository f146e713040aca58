"""Control mode ``base``: an omnidirectional base driven by the joysticks.

Left stick Y (push forward) -> vx (sagittal, m/s), left stick X (push right) -> -vy (robot +Y is
left, coronal), right stick X (push right) -> -wz (turn right). A deadzone (with the remaining range
rescaled to 0..1), maximum speeds and accelerations shape the command; it is zero at once on stale
XR input (no frame), while the optional deadman is released, and on a corrupt stick or deadman value
(not a number, or far outside its range: ``rejected``; a corrupt deadman counts as released).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, ControlMode
from xrtk.plugins.inputs import analog, stick
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotState, XRFrame


@dataclass
class BaseSettings:
    """Joystick base teleoperation. Speeds in m/s and rad/s, accelerations per second."""

    max_linear: float = setting(0.5, "m/s at full stick", min=0.0)
    max_angular: float = setting(1.0, "rad/s at full stick", min=0.0)
    max_linear_accel: float = setting(1.0, "m/s^2 (0 = unlimited)", min=0.0)
    max_angular_accel: float = setting(2.0, "rad/s^2 (0 = unlimited)", min=0.0)
    deadzone: float = setting(0.1, "stick deflection ignored (0..1)", min=0.0, max=0.95)
    deadman: Literal["left.grip", "right.grip", "left.trigger", "right.trigger"] | None = setting(
        None,
        "an analog input (SIDE.grip / SIDE.trigger) held above 0.5 to drive; released = zero command; null = none",
    )


def apply_deadzone(a: np.ndarray, dz: float) -> np.ndarray:
    """Per axis: 0 inside the deadzone, then linear from 0 at the edge to 1 at full deflection."""
    a = np.clip(a, -1.0, 1.0)
    return np.sign(a) * np.maximum(np.abs(a) - dz, 0.0) / (1.0 - dz)


class BaseTeleopMode(ControlMode):
    """(vx, vy, wz) from the joysticks with deadzone, limits and a stale/deadman stop."""

    def __init__(self, settings: BaseSettings, ctx: BuildContext):
        self.s = settings
        desc = ctx.description
        if desc is not None and not desc.base:
            raise ValueError(f"robot {desc.name!r} has no mobile base")
        self.v = np.zeros(3)
        self.stops = 0
        self.rejected = 0
        self.max_cmd = np.zeros(3)

    @property
    def owned_joints(self) -> tuple[str, ...]:
        return ()

    @property
    def owns_base(self) -> bool:
        return True

    def reset(self) -> None:
        self.v[:] = 0.0

    def _stop(self, command: RobotCommand) -> None:
        if self.v.any():
            self.stops += 1
        self.v[:] = 0.0
        command.base_velocity = np.zeros(3)

    def update(self, frame: XRFrame | None, state: RobotState, command: RobotCommand, dt: float) -> None:
        s = self.s
        if frame is None or frame.left is None or frame.right is None:
            self._stop(command)
            return
        if s.deadman is not None:
            side, what = s.deadman.split(".")
            held = analog(getattr(frame.controller(side), what))
            self.rejected += held is None
            if held is None or held < 0.5:
                self._stop(command)
                return
        left, right = stick(frame.left.axis), stick(frame.right.axis)
        if left is None or right is None:
            self.rejected += 1
            self._stop(command)
            return
        lx, ly = apply_deadzone(left, s.deadzone)
        rx = apply_deadzone(right, s.deadzone)[0]
        want = np.array([ly * s.max_linear, -lx * s.max_linear, -rx * s.max_angular])
        lin = np.hypot(want[0], want[1])
        if lin > s.max_linear > 0:  # diagonal pushes do not exceed the maximum speed
            want[:2] *= s.max_linear / lin
        acc = np.array([s.max_linear_accel, s.max_linear_accel, s.max_angular_accel]) * dt
        step = want - self.v
        for k in range(3):
            if acc[k] > 0:
                step[k] = np.clip(step[k], -acc[k], acc[k])
        self.v = self.v + step
        self.max_cmd = np.maximum(self.max_cmd, np.abs(self.v))
        command.base_velocity = self.v.copy()

    def report(self) -> dict:
        return {
            "stops": self.stops,
            "rejected": self.rejected,
            "max_vx": round(float(self.max_cmd[0]), 3),
            "max_vy": round(float(self.max_cmd[1]), 3),
            "max_wz": round(float(self.max_cmd[2]), 3),
        }


@hookimpl
def xrtk_control_modes() -> list[Plugin]:
    return [
        Plugin(
            "base",
            BaseTeleopMode,
            BaseSettings,
            "omnidirectional base from joysticks (vx, vy, yaw rate); deadzone, limits, stale/deadman stop",
        )
    ]
