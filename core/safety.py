"""The safety layer: every command passes through it before the robot sees it. On by default.

Per tick, in order: NaN targets are filled with the previous target (hold); an XR watchdog holds
position when tracking is older than ``max_xr_age_s``; joint targets are clamped to position
limits, then to a per-tick velocity limit (and an acceleration limit); the first commands ramp
smoothly from the measured state. Every clamp and stop is counted for the run summary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xrtk.types import RobotCommand, RobotDescription, RobotState


@dataclass
class SafetySettings:
    """Limits applied to every command (pipeline section ``safety:``)."""

    enabled: bool = field(default=True, metadata={"doc": "turn the whole layer off (simulation only!)"})
    max_xr_age_s: float = field(default=0.1, metadata={"doc": "hold position when XR data is older (s)", "min": 0.0})
    velocity_scale: float = field(
        default=1.0, metadata={"doc": "fraction of each joint's velocity limit a command may use", "min": 0.0, "max": 1.0}
    )
    max_acceleration: float = field(default=0.0, metadata={"doc": "joint acceleration limit (rad/s^2); 0 = off", "min": 0.0})
    ramp_s: float = field(default=1.0, metadata={"doc": "smooth-start ramp from the measured state (s)", "min": 0.0})
    position_margin: float = field(default=0.0, metadata={"doc": "keep this far inside joint limits (rad)", "min": 0.0})


class SafetyLayer:
    """Applies :class:`SafetySettings` to commands for one robot; counts what it did in ``counters``."""

    def __init__(self, settings: SafetySettings, description: RobotDescription, rate_hz: float):
        self.settings = settings
        self.desc = description
        self.dt = 1.0 / rate_hz
        n = len(description.joint_names)
        self.lower = np.asarray(description.lower, float) + settings.position_margin
        self.upper = np.asarray(description.upper, float) - settings.position_margin
        self.vmax = np.asarray(description.velocity_limit, float) * settings.velocity_scale
        self.previous: np.ndarray | None = None
        self.prev_velocity = np.zeros(n)
        self.ticks = 0
        self.counters: dict[str, int] = {
            "position_clamps": 0,
            "velocity_clamps": 0,
            "acceleration_clamps": 0,
            "watchdog_holds": 0,
            "holds": 0,
        }

    def start(self, state: RobotState) -> None:
        self.previous = state.position.copy()
        self.prev_velocity[:] = 0.0
        self.ticks = 0

    def xr_stale(self, age_s: float) -> bool:
        return self.settings.enabled and age_s > self.settings.max_xr_age_s

    def apply(self, command: RobotCommand, state: RobotState) -> None:
        """Make ``command.position`` a full, safe target vector (in place)."""
        if self.previous is None:
            self.start(state)
        assert self.previous is not None
        target = command.position
        nan = np.isnan(target)
        if nan.any():
            target[nan] = self.previous[nan]
        if command.hold:
            self.counters["holds"] += 1
            target[:] = self.previous
            if command.base_velocity is not None:
                command.base_velocity[:] = 0.0
        if not self.settings.enabled:
            self.previous = target.copy()
            return
        clipped = np.clip(target, self.lower, self.upper)
        if not np.array_equal(clipped, target):
            self.counters["position_clamps"] += 1
        step = clipped - self.previous
        ramp = min(1.0, (self.ticks + 1) * self.dt / self.settings.ramp_s) if self.settings.ramp_s > 0 else 1.0
        vmax = self.vmax * ramp
        max_step = vmax * self.dt
        limited = np.clip(step, -max_step, max_step)
        if not np.array_equal(limited, step):
            self.counters["velocity_clamps"] += 1
        if self.settings.max_acceleration > 0:
            v = limited / self.dt
            dv_max = self.settings.max_acceleration * self.dt
            v_lim = np.clip(v, self.prev_velocity - dv_max, self.prev_velocity + dv_max)
            if not np.allclose(v_lim, v):
                self.counters["acceleration_clamps"] += 1
            limited = v_lim * self.dt
            self.prev_velocity = v_lim
        target[:] = self.previous + limited
        self.previous = target.copy()
        self.ticks += 1

    def report(self) -> dict:
        return dict(self.counters)
