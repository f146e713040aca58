"""The safety layer: every command passes through it before the robot sees it. On by default.

It only limits commands. Whether the control modes may use this tick's XR frame (the watchdog, the
emergency stop, button events) is decided once per tick by the operator gate (:mod:`xrtk.operator`),
which the loop builds from this section's ``max_xr_age_s``, ``estop_button`` and ``rearm_button``;
a latched e-stop reaches this layer as ``command.hold = True``.

Per tick, :meth:`SafetyLayer.apply` turns the modes' partial command into a full, safe one, in this
order:

1. non-finite targets: NaN ("no new target") keeps the last target, +-inf is refused the same way
   (counted); the limits are finite whatever the description says;
2. a hold request (``command.hold``: the e-stop): the limiter stops every joint within its limits
   and holds it there (base stops);
3. joint position limits (minus ``position_margin``);
4. the limiter (:mod:`xrtk.limits`): the velocity limit (``velocity_scale`` x each joint's limit,
   scaled by the smooth-start ramp that grows from 0 to 1 over ``ramp_s`` after :meth:`start`, so
   the first commands move away from the *measured* state gently) and, with ``max_acceleration``
   > 0, the acceleration limit: ``limiter: ruckig`` (the default: jerk-limited too, ``max_jerk``,
   and following a moving target without lag) or ``braking`` (the braking curve: never past a
   target that may stop, trailing a fast one by v^2/2a);
5. the end-effector workspace box (``workspace_min``/``workspace_max``, robot base frame, metres):
   forward kinematics (pinocchio on the description's URDF) of every arm's ``ee_frame``; an arm
   whose step would leave the box moves only as far as the box allows (bisection on the step);
   outside the box already, it may only move back toward it.

Every clamp and stop is counted in :meth:`report` (once per tick it happened in).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from xrtk.buttons import Button, ButtonClaim, coerce_button_fields
from xrtk.kinematics import KinematicModel
from xrtk.limits import REACH, BrakingLimiter, Limiter, RuckigLimiter, StepLimiter
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotDescription, RobotState

LimiterName = Literal["ruckig", "braking"]


@dataclass
class SafetySettings:
    """Limits applied to every command (pipeline section ``safety:``)."""

    enabled: bool = setting(True, "turn the whole layer off (simulation only!)")
    max_xr_age_s: float = setting(0.1, "hold position when XR data is older (s)", min=0.0)
    velocity_scale: float = setting(
        1.0, "fraction of each joint's velocity limit a command may use", min=0.0, max=1.0
    )
    max_acceleration: float = setting(
        20.0, "joint acceleration limit (rad/s^2 or m/s^2); 0 = off (velocity limit only)", min=0.0
    )
    max_jerk: float = setting(
        5000.0, "joint jerk limit of the ruckig limiter (rad/s^3 or m/s^3); 0 = off", min=0.0
    )
    limiter: LimiterName = setting(
        "ruckig",
        "acceleration limiter: ruckig (jerk-limited, tracks a moving target without lag) or braking "
        "(never past a target that may stop; trails a fast one by v^2/2a)",
    )
    ramp_s: float = setting(1.0, "smooth-start ramp from the measured state (s)", min=0.0)
    position_margin: float = setting(0.0, "keep this far inside joint limits (rad)", min=0.0)
    workspace_min: tuple[float, float, float] | None = setting(
        None, "end-effector box lower corner (x, y, z) in the robot base frame (m); null = off"
    )
    workspace_max: tuple[float, float, float] | None = setting(
        None, "end-effector box upper corner (x, y, z) (m); null = off"
    )
    workspace_frames: list[str] = setting(
        [], "frames kept in the box; empty = every arm's end-effector frame"
    )
    estop_button: Button | None = setting(
        Button("left", "menu"), "controller button that latches the emergency stop (robot holds); null = none"
    )
    rearm_button: Button | None = setting(
        Button("left", "primary"),
        "button that re-arms after an e-stop (e-stop button released and both grips open first)",
    )

    def __post_init__(self) -> None:
        coerce_button_fields(self, ("estop_button", "rearm_button"))  # from Python code: the spelling
        if self.limiter not in get_args(LimiterName):
            raise ValueError(f"limiter {self.limiter!r}: choose one of: {', '.join(get_args(LimiterName))}")
        for name in ("max_acceleration", "max_jerk"):
            value = getattr(self, name)
            if not (0.0 <= value < math.inf):
                raise ValueError(f"{name} {value}: must be a finite number >= 0 (0 = off)")
        if (self.workspace_min is None) != (self.workspace_max is None):
            raise ValueError("workspace_min and workspace_max go together (both set, or both null)")
        if (
            self.workspace_min is not None
            and self.workspace_max is not None
            and not all(a < b for a, b in zip(self.workspace_min, self.workspace_max))
        ):
            raise ValueError(
                f"workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max}"
            )

    def claimed_buttons(self) -> list[ButtonClaim]:
        """The e-stop's buttons (none when the layer is off: then there is no e-stop)."""
        if not self.enabled:
            return []
        named = (("estop_button", "latches the emergency stop"), ("rearm_button", "re-arms after an e-stop"))
        return [
            ButtonClaim(b, name, purpose) for name, purpose in named if (b := getattr(self, name)) is not None
        ]


class ForwardKinematics:
    """Positions (m) of named frames of the robot for a joint vector over its ``joint_names``: the
    workspace box's view of :class:`xrtk.kinematics.KinematicModel` (mimic joints follow)."""

    def __init__(self, description: RobotDescription, frames: list[str]):
        if not description.urdf:
            raise ValueError(f"robot {description.name!r} has no URDF: the workspace box needs one")
        self.model = KinematicModel.of(description)
        try:
            self.frames = self.model.frame_ids(frames)
        except KeyError as exc:
            raise ValueError(f"workspace frame: {exc.args[0]}") from None

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """(n_frames, 3) frame positions at joint vector ``q``."""
        return self.model.positions(q, self.frames)


def make_limiter(settings: SafetySettings, lower: np.ndarray, upper: np.ndarray, dt: float) -> Limiter:
    """The motion limiter the settings ask for (velocity only when ``max_acceleration`` is 0)."""
    n = len(lower)
    if settings.max_acceleration <= 0:
        return StepLimiter(n, dt)
    if settings.limiter == "braking":
        return BrakingLimiter(n, dt, settings.max_acceleration)
    return RuckigLimiter(lower, upper, dt, settings.max_acceleration, settings.max_jerk)


class SafetyLayer:
    """Applies :class:`SafetySettings` to commands for one robot; counts what it did in ``counters``."""

    def __init__(self, settings: SafetySettings, description: RobotDescription, rate_hz: float):
        self.settings = settings
        self.desc = description
        self.dt = 1.0 / rate_hz
        # finite and moderate whatever the description says (Ruckig's arithmetic needs both)
        lower = np.nan_to_num(np.asarray(description.lower, float), nan=-REACH) + settings.position_margin
        upper = np.nan_to_num(np.asarray(description.upper, float), nan=REACH) - settings.position_margin
        self.lower, self.upper = np.clip(lower, -REACH, REACH), np.clip(upper, -REACH, REACH)
        vlim = np.nan_to_num(np.asarray(description.velocity_limit, float), nan=0.0, posinf=REACH)
        self.vmax = np.clip(vlim, 0.0, REACH) * settings.velocity_scale
        self.limiter = make_limiter(settings, self.lower, self.upper, self.dt)
        self.previous: np.ndarray | None = None  # the last safe target
        self.ticks = 0
        self.elapsed = 0.0  # since start(): the smooth-start ramp's clock
        self.period = self.dt  # the limiter's current step time
        self.ramping = True  # the smooth-start ramp still scales the velocity limit
        self.counters: dict[str, int] = {
            "position_clamps": 0,
            "velocity_clamps": 0,
            "ramp_clamps": 0,
            "acceleration_clamps": 0,
            "workspace_clamps": 0,
            "non_finite_targets": 0,
            "holds": 0,
        }
        self._workspace: list[tuple[np.ndarray, ForwardKinematics]] = []
        if settings.enabled and settings.workspace_min is not None:
            self._setup_workspace()

    # -- workspace -----------------------------------------------------------------------------
    def _setup_workspace(self) -> None:
        s, d = self.settings, self.desc
        self.box_min = np.asarray(s.workspace_min, float)
        self.box_max = np.asarray(s.workspace_max, float)
        if s.workspace_frames:
            groups = []
            for (
                f
            ) in s.workspace_frames:  # a frame moves with the arm whose ee_frame it is, else with all joints
                arm = next((a for a in d.arms.values() if a.ee_frame == f), None)
                groups.append((d.indices(arm.joints) if arm else np.arange(len(d.joint_names)), [f]))
        else:
            groups = [(d.indices(a.joints), [a.ee_frame]) for a in d.arms.values()]
        if not groups:
            raise ValueError(
                f"safety.workspace: robot {d.name!r} has no arms; name frames in workspace_frames"
            )
        self._workspace = [(joints, ForwardKinematics(d, frames)) for joints, frames in groups]

    def _violation(self, p: np.ndarray) -> float:
        """How far (m) positions ``p`` (k, 3) are outside the box (0 inside)."""
        return float(np.max(np.maximum(self.box_min - p, 0.0) + np.maximum(p - self.box_max, 0.0)))

    def _limit_workspace(self, target: np.ndarray) -> bool:
        """Arms whose new target leaves the box move only as far as it allows; True if any did."""
        assert self.previous is not None
        clamped = False
        for joints, fk in self._workspace:
            if self._violation(fk(target)) <= 0.0:
                continue
            start = self.previous.copy()
            before = self._violation(fk(start))
            step = target[joints] - start[joints]
            lo, hi = 0.0, 1.0  # largest fraction of the step that stays inside (or no worse than before)
            for _ in range(10):
                mid = 0.5 * (lo + hi)
                trial = start.copy()
                trial[joints] += mid * step
                v = self._violation(fk(trial))
                if v <= 0.0 or (before > 0.0 and v < before):
                    lo = mid
                else:
                    hi = mid
            target[joints] = start[joints] + lo * step
            self.limiter.settle(joints, target)  # the arm stopped at the wall: it continues from rest
            clamped = True
        return clamped

    # -- the command path ----------------------------------------------------------------------
    def start(self, state: RobotState) -> None:
        """Begin (again) from the measured state: the smooth-start ramp restarts.

        A non-finite measured joint starts from the middle of its limits (nothing non-finite
        reaches the limiter, so none reaches the robot)."""
        q = np.where(np.isfinite(state.position), state.position, 0.5 * (self.lower + self.upper))
        self.previous = q.copy()
        self.limiter.reset(q)
        self.ticks = 0
        self.elapsed = 0.0
        self.ramping = True  # the first tick sets the limiter's velocity limit

    def apply(self, command: RobotCommand, state: RobotState, dt: float | None = None) -> None:
        """Make ``command.position`` a full, safe target vector (in place).

        ``dt``: the time (s) since the last command, when the loop's period varies (a loop paced by
        the headset's frames); the limits hold in real time then. None: the nominal period
        (1 / rate_hz). It is kept within 0.5-2x the nominal period (a stalled loop does not earn a
        long step)."""
        if self.previous is None:
            self.start(state)
        assert self.previous is not None
        if dt is not None:
            self._set_period(dt)
        target = command.position
        # one test for the common tick: every target finite and inside the limits (NaN compares false)
        inside = np.count_nonzero((target >= self.lower) & (target <= self.upper)) == len(target)
        if not inside and np.count_nonzero(np.isfinite(target)) != len(target):  # NaN or +-inf
            self._fill(target, self.limiter.goal if self.settings.enabled else self.previous)
        if not self.settings.enabled:
            if command.hold:
                self.counters["holds"] += 1
                self._stop_base(command)
                target[:] = self.previous
            self.previous[:] = target
            return
        self._ramp()
        if command.hold:
            self.counters["holds"] += 1
            self._stop_base(command)
            target[:] = self.limiter.stop()  # after the hold, "no new target" stays where it stopped
        else:
            self._limit(target, inside)
        if self._workspace and self._limit_workspace(target):
            self.counters["workspace_clamps"] += 1
        self.previous[:] = target
        self.ticks += 1
        self.elapsed += self.period

    def _set_period(self, dt: float) -> None:
        dt = min(max(float(dt), 0.5 * self.dt), 2.0 * self.dt) if math.isfinite(dt) else self.dt
        if dt != self.period:
            self.period = dt
            self.limiter.set_period(dt)

    def _fill(self, target: np.ndarray, last: np.ndarray) -> None:
        """NaN: no new target (keep the last one); +-inf: refused the same way, and counted."""
        bad = ~np.isfinite(target)
        if np.isinf(target).any():
            self.counters["non_finite_targets"] += 1
        target[bad] = last[bad]

    def _ramp(self) -> None:
        """The smooth-start ramp: the limiter's velocity limit grows from 0 to ``vmax`` over
        ``ramp_s`` (set each tick of the ramp and once when it ends)."""
        if not self.ramping:
            return
        s = self.settings
        ramp = min(1.0, (self.elapsed + self.period) / s.ramp_s) if s.ramp_s > 0 else 1.0
        self.limiter.set_velocity_limit(self.vmax * ramp)
        self.ramping = ramp < 1.0

    def _limit(self, target: np.ndarray, inside: bool) -> None:
        """Position limits, then the limiter (velocity, acceleration, jerk) toward the clipped target."""
        if not inside:
            clipped = np.minimum(np.maximum(target, self.lower), self.upper)
            if np.count_nonzero(clipped != target):
                self.counters["position_clamps"] += 1
            target[:] = clipped
        lim = self.limiter
        target[:] = lim.step(target)
        if lim.fast:
            self.counters["velocity_clamps"] += 1
            if self.ramping:  # clamped while the smooth-start ramp still holds the limit down
                self.counters["ramp_clamps"] += 1
        elif lim.limited:
            self.counters["acceleration_clamps"] += 1

    @staticmethod
    def _stop_base(command: RobotCommand) -> None:
        if command.base_velocity is not None:
            command.base_velocity[:] = 0.0

    def report(self) -> dict[str, Any]:
        return {**self.counters, **self.limiter.report()}
