"""The safety layer: every command passes through it before the robot sees it. On by default.

Before the control modes run, :meth:`SafetyLayer.xr_stale` gates the XR frame: tracking older than
``max_xr_age_s`` (the watchdog) or a latched emergency stop gives the modes no frame (they hold, and
the loop calls their ``reset()`` so motion resumes only on a fresh clutch).

Then, per tick, :meth:`SafetyLayer.apply` turns the modes' partial command into a full, safe one,
in this order:

1. NaN targets ("no new target") are filled with the previous safe target;
2. a hold request or a latched e-stop replaces every target by the previous one (base stops);
3. joint position limits (minus ``position_margin``);
4. velocity limits: ``velocity_scale`` x each joint's limit, scaled by the smooth-start ramp that
   grows from 0 to 1 over ``ramp_s`` after :meth:`start` (the first commands move away from the
   *measured* state gently);
5. acceleration limits (``max_acceleration`` > 0): a braking-curve limiter, so a target that
   stops is approached without overshoot or ringing (the commanded velocity never exceeds the
   speed from which the joint can still stop at the target with that deceleration);
6. the end-effector workspace box (``workspace_min``/``workspace_max``, robot base frame, metres):
   forward kinematics (pinocchio on the description's URDF) of every arm's ``ee_frame``; an arm
   whose step would leave the box moves only as far as the box allows (bisection on the step);
   outside the box already, it may only move back toward it.

Every clamp and stop is counted in :meth:`report` (once per tick it happened in).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from xrtk.types import RobotCommand, RobotDescription, RobotState, XRFrame

#: buttons an e-stop (or re-arm) can be mapped to: "<side>.<button>"
BUTTONS = tuple(f"{side}.{b}" for side in ("left", "right") for b in ("primary", "secondary", "menu", "axis_click"))


@dataclass
class SafetySettings:
    """Limits applied to every command (pipeline section ``safety:``)."""

    enabled: bool = field(default=True, metadata={"doc": "turn the whole layer off (simulation only!)"})
    max_xr_age_s: float = field(default=0.1, metadata={"doc": "hold position when XR data is older (s)", "min": 0.0})
    velocity_scale: float = field(
        default=1.0, metadata={"doc": "fraction of each joint's velocity limit a command may use", "min": 0.0, "max": 1.0}
    )
    max_acceleration: float = field(default=20.0, metadata={"doc": "joint acceleration limit (rad/s^2 or m/s^2); 0 = off", "min": 0.0})
    ramp_s: float = field(default=1.0, metadata={"doc": "smooth-start ramp from the measured state (s)", "min": 0.0})
    position_margin: float = field(default=0.0, metadata={"doc": "keep this far inside joint limits (rad)", "min": 0.0})
    workspace_min: tuple[float, float, float] | None = field(
        default=None, metadata={"doc": "end-effector box lower corner (x, y, z) in the robot base frame (m); null = off"})
    workspace_max: tuple[float, float, float] | None = field(
        default=None, metadata={"doc": "end-effector box upper corner (x, y, z) (m); null = off"})
    workspace_frames: list[str] = field(
        default_factory=list, metadata={"doc": "frames kept in the box; empty = every arm's end-effector frame"})
    estop_button: str = field(default="left.menu", metadata={
        "doc": "controller button that latches the emergency stop (robot holds): " + ", ".join(BUTTONS) + " or none"})
    rearm_button: str = field(default="left.primary", metadata={
        "doc": "button that re-arms after an e-stop (e-stop button released and both grips open first)"})

    def __post_init__(self) -> None:
        for name in ("estop_button", "rearm_button"):
            v = getattr(self, name)
            if v != "none" and v not in BUTTONS:
                raise ValueError(f"{name}: {v!r} is not a button; choose one of: {', '.join(BUTTONS)}, none")
        if (self.workspace_min is None) != (self.workspace_max is None):
            raise ValueError("workspace_min and workspace_max go together (both set, or both null)")
        if self.workspace_min is not None and not all(a < b for a, b in zip(self.workspace_min, self.workspace_max)):
            raise ValueError(f"workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max}")


def _button(frame: XRFrame | None, spec: str) -> bool:
    if frame is None or spec == "none":
        return False
    side, name = spec.split(".")
    c = frame.controller(side)
    return bool(c is not None and getattr(c, name))


def import_pinocchio():
    """``import pinocchio`` without its import-time hppfcl DeprecationWarning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # pinocchio imports hppfcl, which says "use coal"
        import pinocchio

    return pinocchio


class ForwardKinematics:
    """Positions (m) of named frames of ``description.urdf`` for a joint vector over ``joint_names``.

    Joints of the URDF that are not in ``joint_names`` stay at zero, except mimic joints listed in
    ``description.extras["mimic"]`` (follower -> (leader, multiplier, offset)), which follow.
    """

    def __init__(self, description: RobotDescription, frames: list[str]):
        if not description.urdf:
            raise ValueError(f"robot {description.name!r} has no URDF: the workspace box needs forward kinematics")
        pin = self.pin = import_pinocchio()
        self.model = pin.buildModelFromUrdf(description.urdf)
        self.data = self.model.createData()
        self.q = pin.neutral(self.model)
        self.idx = np.array([self._qidx(j) for j in description.joint_names])
        mimic = description.extras.get("mimic", {}) if description.extras else {}
        self.mimic = [(self._qidx(f), description.index(leader), mult, off)
                      for f, (leader, mult, off) in mimic.items() if self.model.existJointName(f)]
        self.frames = []
        for f in frames:
            if not self.model.existFrame(f):
                raise ValueError(f"workspace frame {f!r} is not in {description.urdf}")
            self.frames.append(self.model.getFrameId(f))

    def _qidx(self, joint: str) -> int:
        if not self.model.existJointName(joint):
            return -1
        jid = self.model.getJointId(joint)
        return int(self.model.idx_qs[jid]) if self.model.nqs[jid] == 1 else -1

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """(n_frames, 3) frame positions at joint vector ``q``."""
        ok = self.idx >= 0
        self.q[self.idx[ok]] = q[ok]
        for qi, leader, mult, off in self.mimic:
            if qi >= 0:
                self.q[qi] = mult * q[leader] + off
        self.pin.forwardKinematics(self.model, self.data, self.q)
        out = np.empty((len(self.frames), 3))
        for k, fid in enumerate(self.frames):
            out[k] = self.pin.updateFramePlacement(self.model, self.data, fid).translation
        return out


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
            "ramp_clamps": 0,
            "acceleration_clamps": 0,
            "workspace_clamps": 0,
            "watchdog_holds": 0,
            "estops": 0,
            "estop_ticks": 0,
            "holds": 0,
        }
        self.estopped = False
        self._estop_seen_release = False
        self._rearm_prev = False
        self._was_stale = True  # the loop starts "stale" too: the first fresh frame is no event
        self.age_stale = True  # the last xr_stale() call found the tracking too old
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
            for f in s.workspace_frames:  # a frame moves with the arm whose ee_frame it is, else with all joints
                arm = next((a for a in d.arms.values() if a.ee_frame == f), None)
                groups.append((d.indices(arm.joints) if arm else np.arange(len(d.joint_names)), [f]))
        else:
            groups = [(d.indices(a.joints), [a.ee_frame]) for a in d.arms.values()]
        if not groups:
            raise ValueError(f"safety.workspace: robot {d.name!r} has no arms; name frames in workspace_frames")
        self._workspace = [(joints, ForwardKinematics(d, frames)) for joints, frames in groups]

    def _violation(self, p: np.ndarray) -> float:
        """How far (m) positions ``p`` (k, 3) are outside the box (0 inside)."""
        return float(np.max(np.maximum(self.box_min - p, 0.0) + np.maximum(p - self.box_max, 0.0)))

    def _limit_workspace(self, target: np.ndarray) -> bool:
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
            clamped = True
        return clamped

    # -- gates ---------------------------------------------------------------------------------
    def start(self, state: RobotState) -> None:
        """Begin (again) from the measured state: the smooth-start ramp restarts."""
        self.previous = state.position.copy()
        self.prev_velocity[:] = 0.0
        self.ticks = 0

    def xr_stale(self, age_s: float, frame: XRFrame | None = None) -> bool:
        """True when the control modes must not see this frame: tracking older than ``max_xr_age_s``
        (the watchdog) or a latched emergency stop (``frame`` supplies the e-stop buttons)."""
        if not self.settings.enabled:
            self.age_stale = False
            return False
        stale = self.age_stale = age_s > self.settings.max_xr_age_s
        if stale and not self._was_stale:
            self.counters["watchdog_holds"] += 1
        self._was_stale = stale
        estop = self.update_estop(None if stale else frame)
        return stale or estop

    def update_estop(self, frame: XRFrame | None) -> bool:
        """Latch the e-stop on its button; re-arm only after it was released and the re-arm button is
        pressed with both grips open. Returns whether the e-stop is latched."""
        s = self.settings
        pressed = _button(frame, s.estop_button)
        if pressed and not self.estopped:
            self.estopped = True
            self._estop_seen_release = False
            self.counters["estops"] += 1
        elif self.estopped and frame is not None:
            if not pressed:
                self._estop_seen_release = True
            rearm = _button(frame, s.rearm_button)
            grips_open = all((c is None or c.grip < 0.5) for c in (frame.left, frame.right))
            if rearm and not self._rearm_prev and self._estop_seen_release and grips_open and not pressed:
                self.estopped = False
            self._rearm_prev = rearm
            return self.estopped
        self._rearm_prev = _button(frame, s.rearm_button)
        return self.estopped

    # -- the command path ----------------------------------------------------------------------
    def apply(self, command: RobotCommand, state: RobotState) -> None:
        """Make ``command.position`` a full, safe target vector (in place)."""
        if self.previous is None:
            self.start(state)
        assert self.previous is not None
        target = command.position
        nan = np.isnan(target)
        if nan.any():
            target[nan] = self.previous[nan]
        if self.estopped and self.settings.enabled:
            self.counters["estop_ticks"] += 1
            command.hold = True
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
        full_step = self.vmax * self.dt
        max_step = full_step * ramp
        limited = np.clip(step, -max_step, max_step)
        if not np.array_equal(limited, step):
            self.counters["velocity_clamps"] += 1
            if ramp < 1.0:  # clamped while the smooth-start ramp still holds the limit down
                self.counters["ramp_clamps"] += 1
        if self.settings.max_acceleration > 0:
            limited = self._limit_acceleration(limited, step)
        target[:] = self.previous + limited
        if self._workspace and self._limit_workspace(target):
            self.counters["workspace_clamps"] += 1
        self.prev_velocity = (target - self.previous) / self.dt
        self.previous = target.copy()
        self.ticks += 1

    def _limit_acceleration(self, limited: np.ndarray, step: np.ndarray) -> np.ndarray:
        """Limit the change of velocity to ``max_acceleration`` without overshooting the target.

        ``step`` is the full distance to the (clamped) target. The braking speed is the largest v
        from which a discrete sequence v, v - a dt, v - 2 a dt, ... (each tick moving its velocity
        times dt) ends *exactly* on the target with a last step no faster than a dt: in units of
        a dt (speed) and a dt^2 (distance), v = m + f with m(m+1)/2 < E <= (m+1)(m+2)/2 and
        f = (E - m(m+1)/2) / (m+1).
        """
        a, dt = self.settings.max_acceleration, self.dt
        e = np.abs(step)
        big_e = e / (a * dt * dt)
        m = np.maximum(0.0, np.ceil((-3.0 + np.sqrt(1.0 + 8.0 * big_e)) / 2.0 - 1e-9))
        f = (big_e - m * (m + 1) / 2) / (m + 1)
        v_brake = (m + np.clip(f, 0.0, 1.0)) * a * dt
        v_want = limited / dt
        v_want = np.clip(v_want, -v_brake, v_brake)
        dv = a * dt
        v = np.clip(v_want, self.prev_velocity - dv, self.prev_velocity + dv)
        # never move past the target (the braking curve keeps this rare; it matters at tiny errors)
        v = np.where(np.abs(v * dt) > e, step / dt, v)
        if not np.allclose(v, limited / dt, rtol=0.0, atol=1e-12):
            self.counters["acceleration_clamps"] += 1
        return v * dt

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.counters)
        out["estopped"] = self.estopped
        return out
