"""Joint motion limiters: the last step of the safety layer's command path.

A limiter turns the goal of each tick (a full joint vector, already finite and inside the position
limits) into the next commanded position, within the velocity limit it is given that tick (the
smooth-start ramp scales it) and, for the two with an acceleration limit, within that limit; it
can always stop inside the limits (:meth:`Limiter.stop`, the hold path). Three of them:

- :class:`RuckigLimiter` (``limiter: ruckig``, the default): time-optimal, jerk-limited online
  trajectory generation (the ``ruckig`` package, one instance over every joint, each joint
  independent). The goal's velocity and acceleration are estimated from successive goals and
  given to Ruckig as the target state, so a moving goal is tracked without lag; a goal that jumps
  faster than the joint may move is approached to a standstill instead.
- :class:`BrakingLimiter` (``limiter: braking``): the braking curve, never past a goal that may stop
  at any moment; it trails a goal faster than a dt by about v^2 / 2a.
- :class:`StepLimiter` (``max_acceleration: 0``): the velocity limit alone.

All state is kept as float64 arrays over the joints; a tick allocates only what the ``ruckig``
binding needs (lists in, lists out).
"""

from __future__ import annotations

import math

import numpy as np
import ruckig

#: no position used by a limiter is farther than this from zero (rad or m): a description with
#: infinite joint limits still hands Ruckig only numbers its arithmetic handles
REACH = 1e4
#: the smallest velocity limit handed to Ruckig (it refuses 0; velocity_scale 0 means "stay")
MIN_VELOCITY = 1e-9
#: the goal's velocity is followed up to this fraction of the limit: the rest is the room the joint
#: needs to catch up with it (a frame moving at the limit itself leaves none: Ruckig fails then)
HEADROOM = 0.9


class Limiter:
    """The commanded state of every joint (``position``, ``velocity``) and how the next one is made.

    ``limited`` tells whether the last :meth:`step` commanded something other than its goal.
    """

    def __init__(self, n: int, dt: float):
        self.dt = dt
        self.position = np.zeros(n)
        self.velocity = np.zeros(n)
        self.limited = False
        self.limit_stops = 0  # steps a joint was stopped at a position limit (the last net)
        self.errors = 0  # limiter calls that failed (the joints stopped instead)

    def reset(self, position: np.ndarray) -> None:
        """Start again at ``position``, at rest."""
        self.position = np.array(position, dtype=float)
        self.velocity = np.zeros_like(self.position)

    def settle(self, joints: np.ndarray, position: np.ndarray) -> None:
        """``joints`` were put at ``position`` by a clamp after this limiter: they continue from
        there, at rest (the workspace box, which stops an arm at its wall)."""
        self.position[joints] = position[joints]
        self.velocity[joints] = 0.0

    def report(self) -> dict[str, int]:
        return {"limit_stops": self.limit_stops, "limiter_errors": self.errors}

    def step(self, goal: np.ndarray, vmax: np.ndarray) -> np.ndarray:
        """The next commanded position toward ``goal`` with joint speeds within ``vmax``."""
        raise NotImplementedError

    def stop(self, vmax: np.ndarray) -> np.ndarray:
        """The next commanded position of a stop (the hold path): every joint slows to a standstill
        within the limits and stays there."""
        raise NotImplementedError


class StepLimiter(Limiter):
    """Velocity limit only: each joint's step is clipped to ``vmax * dt`` (it stops at once)."""

    def step(self, goal: np.ndarray, vmax: np.ndarray) -> np.ndarray:
        max_step = vmax * self.dt
        step = np.clip(goal - self.position, -max_step, max_step)
        self.limited = False  # the velocity clamp is counted by the safety layer, nothing else shapes
        self.velocity = step / self.dt
        self.position = self.position + step
        return self.position

    def stop(self, vmax: np.ndarray) -> np.ndarray:
        self.velocity[:] = 0.0
        return self.position


class BrakingLimiter(Limiter):
    """The braking curve: the commanded speed never exceeds the speed from which the joint can still
    stop *on* the goal with deceleration ``max_acceleration``; velocity changes at most a dt per tick.

    ``step`` is the full distance to the goal. The braking speed is the largest v from which a
    discrete sequence v, v - a dt, v - 2 a dt, ... (each tick moving its velocity times dt) ends
    *exactly* on the goal with a last step no faster than a dt: in units of a dt (speed) and
    a dt^2 (distance), v = m + f with m(m+1)/2 < E <= (m+1)(m+2)/2 and f = (E - m(m+1)/2) / (m+1).
    """

    def __init__(self, n: int, dt: float, max_acceleration: float):
        super().__init__(n, dt)
        self.a = max_acceleration

    def step(self, goal: np.ndarray, vmax: np.ndarray) -> np.ndarray:
        a, dt = self.a, self.dt
        step = goal - self.position
        e = np.abs(step)
        big_e = e / (a * dt * dt)
        m = np.maximum(0.0, np.ceil((-3.0 + np.sqrt(1.0 + 8.0 * big_e)) / 2.0 - 1e-9))
        f = (big_e - m * (m + 1) / 2) / (m + 1)
        v_cap = np.minimum((m + np.clip(f, 0.0, 1.0)) * a * dt, vmax)
        v_want = np.clip(step / dt, -v_cap, v_cap)
        dv = a * dt
        v = np.clip(v_want, self.velocity - dv, self.velocity + dv)
        # never move past the goal (the braking curve keeps this rare; it matters at tiny errors)
        v = np.where(np.abs(v * dt) > e, step / dt, v)
        self.limited = bool(np.any(np.abs(v * dt - step) > 1e-12))
        self.velocity = v
        self.position = self.position + v * dt
        return self.position

    def stop(self, vmax: np.ndarray) -> np.ndarray:
        dv = self.a * self.dt
        self.velocity = np.sign(self.velocity) * np.maximum(np.abs(self.velocity) - dv, 0.0)
        self.position = self.position + self.velocity * self.dt
        return self.position


def stop_speed(distance: np.ndarray, a: float, j: float) -> np.ndarray:
    """The largest speed from which a joint at rest acceleration stops within ``distance`` with
    deceleration ``a`` and jerk ``j`` (``inf``: no jerk limit): the root of v^2/2a + v a/2j = d,
    an upper bound of the jerk-limited stopping distance (it is exact for v >= a^2/j)."""
    d = np.maximum(distance, 0.0)
    if math.isinf(j):
        return np.sqrt(2.0 * a * d)
    k = a * a / j
    return 0.5 * (np.sqrt(k * k + 8.0 * a * d) - k)


def stop_distance(v: np.ndarray, acc: np.ndarray, a: float, j: float) -> np.ndarray:
    """An upper bound of how far (positive: in the direction of ``v``'s sign convention, toward
    +) a joint moving at ``v`` with acceleration ``acc`` still travels before it stands still,
    braking with deceleration ``a`` and jerk ``j``: first its acceleration ramps down to zero
    (gaining acc^2/2j of speed), then it stops from that speed (v^2/2a + v a/2j)."""
    up = np.maximum(acc, 0.0)
    if math.isinf(j):
        v1 = np.maximum(v, 0.0)
        return v1 * v1 / (2.0 * a)
    ramp = np.maximum(v, 0.0) * up / j + up**3 / (3.0 * j * j)
    v1 = np.maximum(v + up * up / (2.0 * j), 0.0)
    return ramp + v1 * v1 / (2.0 * a) + v1 * a / (2.0 * j)


class RuckigLimiter(Limiter):
    """Ruckig over every joint (``Synchronization.No``: each joint time-optimal on its own), in the
    goal's moving frame.

    Each tick the goal's velocity ``v_t`` is estimated from the last two goals, and Ruckig drives
    the joint's state *relative to the goal moving at that velocity* (position x - goal, velocity
    v - v_t, same acceleration) to zero, with the velocity limits shifted by ``v_t`` so the
    absolute speed stays within ``vmax`` (the acceleration and jerk limits are the same in a frame
    moving at constant velocity). A goal moving at constant velocity is therefore reached in
    minimal time *where it will be*, and then followed exactly, without lag and without backing up
    for a run-up. The estimate is zero where the goal moves faster than ``vmax`` (a jump: the joint
    goes there and stops, no velocity it cannot hold) and is held down near the position limits so
    a stop from the moving goal still fits inside them. The trajectory is continuous in position,
    velocity and acceleration from tick to tick (each tick starts from the last commanded state).

    Inputs are finite by construction (the safety layer clips goals to finite limits); a
    :class:`ruckig.RuckigError` (never seen) stops the joints instead (counted in ``errors``).
    """

    def __init__(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        dt: float,
        max_acceleration: float,
        max_jerk: float,
    ):
        n = len(lower)
        super().__init__(n, dt)
        self.lower, self.upper = lower, upper
        self.a = max_acceleration
        self.j = max_jerk if max_jerk > 0 else math.inf
        self.otg = ruckig.Ruckig(n, dt)
        self.inp = inp = ruckig.InputParameter(n)
        self.out = ruckig.OutputParameter(n)
        inp.synchronization = ruckig.Synchronization.No
        inp.max_acceleration = [self.a] * n
        inp.max_jerk = [self.j] * n
        inp.target_position = [0.0] * n  # in the goal's frame the target is always the origin at rest
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        self._vmax: np.ndarray | None = None
        self.near = np.zeros(n)  # closer to a limit than twice the stop from vmax: target speed capped
        self._moving = True  # the last call was a step (position interface), not a stop
        self.reset(np.zeros(n))

    def reset(self, position: np.ndarray) -> None:
        super().reset(position)
        self.goal = self.position.copy()
        self.acceleration = np.zeros_like(self.position)

    def settle(self, joints: np.ndarray, position: np.ndarray) -> None:
        super().settle(joints, position)
        self.acceleration[joints] = 0.0
        self.goal[joints] = position[joints]

    def _set_vmax(self, vmax: np.ndarray) -> None:
        if self._vmax is None or not np.array_equal(vmax, self._vmax):
            self._vmax = vmax.copy()
            self.near = 1.5 * stop_distance(vmax, np.full_like(vmax, self.a), self.a, self.j)

    def goal_velocity(self, goal: np.ndarray, vmax: np.ndarray) -> np.ndarray:
        """The goal's estimated velocity: its last step over dt (a mean over more ticks measured
        worse in the default run), zero for a jump (a step faster than the joint may move: the
        joint goes there and stops), capped near the limits so a stop from the moving goal fits."""
        v = (goal - self.goal) / self.dt
        v *= np.abs(v) <= vmax
        np.clip(v, -HEADROOM * vmax, HEADROOM * vmax, out=v)  # room to catch up with the goal
        lo, hi = goal - self.lower, self.upper - goal
        if (lo < self.near).any() or (hi < self.near).any():
            np.clip(v, -stop_speed(lo, self.a, self.j), stop_speed(hi, self.a, self.j), out=v)
        return v

    def step(self, goal: np.ndarray, vmax: np.ndarray) -> np.ndarray:
        self._set_vmax(vmax)
        v_t = self.goal_velocity(goal, vmax)
        self.goal = goal.copy()
        if not self._moving:
            self.inp.control_interface = ruckig.ControlInterface.Position
            self._moving = True
        before = self.position, self.velocity, self.acceleration
        if not self._track(goal, v_t, vmax):
            return self.stop(vmax)
        late = self._cannot_stop_inside()
        if late is not None:  # those joints go for the limit they head to, at rest, from the last state
            self.position, self.velocity, self.acceleration = before
            goal = np.where(np.isnan(late), goal, late)
            v_t[~np.isnan(late)] = 0.0
            if not self._track(goal, v_t, vmax):
                return self.stop(vmax)
        self._keep_inside()
        self.limited = bool(np.any(np.abs(self.position - self.goal) > 1e-9))
        return self.position

    def _track(self, goal: np.ndarray, v_t: np.ndarray, vmax: np.ndarray) -> bool:
        """One step toward ``goal`` moving at ``v_t``, in its frame (False on a Ruckig error)."""
        inp = self.inp
        # the goal is where the joint should be at the end of this step: one step earlier, its
        # moving frame was at goal - v_t dt (where the current state is compared with it)
        inp.current_position = (self.position - goal + v_t * self.dt).tolist()
        inp.current_velocity = (self.velocity - v_t).tolist()
        inp.current_acceleration = self.acceleration.tolist()
        inp.max_velocity = np.maximum(vmax - v_t, MIN_VELOCITY).tolist()
        inp.min_velocity = np.minimum(-vmax - v_t, -MIN_VELOCITY).tolist()
        return self._update(goal, v_t)

    def _cannot_stop_inside(self) -> np.ndarray | None:
        """For each joint whose new state could no longer stop before a position limit, that limit
        (NaN for the others); None when there is none (checked only near a limit)."""
        p = self.position
        hi, lo = self.upper - p, p - self.lower
        if not ((hi < self.near).any() or (lo < self.near).any()):
            return None
        v, acc = self.velocity, self.acceleration
        late_hi = stop_distance(v, acc, self.a, self.j) > hi
        late_lo = stop_distance(-v, -acc, self.a, self.j) > lo
        if not (late_hi.any() or late_lo.any()):
            return None
        return np.where(late_hi, self.upper, np.where(late_lo, self.lower, np.nan))

    def stop(self, vmax: np.ndarray) -> np.ndarray:
        self._set_vmax(vmax)
        self.goal = self.position.copy()
        self.limited = True
        if not (self.velocity.any() or self.acceleration.any()):  # standing still: stays exactly
            return self.position
        inp = self.inp
        if self._moving:
            inp.control_interface = ruckig.ControlInterface.Velocity
            self._moving = False
        inp.current_position = self.position.tolist()
        inp.current_velocity = self.velocity.tolist()
        inp.current_acceleration = self.acceleration.tolist()
        inp.max_velocity = np.maximum(vmax, MIN_VELOCITY).tolist()
        inp.min_velocity = (-np.maximum(vmax, MIN_VELOCITY)).tolist()
        zero = np.zeros_like(self.position)
        if not self._update(zero, zero):  # cannot happen with a finite state: then stay where it is
            self.velocity[:] = 0.0
            self.acceleration[:] = 0.0
        still = (np.abs(self.velocity) < 1e-9) & (np.abs(self.acceleration) < 1e-6)
        self.velocity[still] = 0.0  # rounding residue of a finished stop: at rest, exactly
        self.acceleration[still] = 0.0
        self._keep_inside()
        self.goal = self.position.copy()
        return self.position

    def _keep_inside(self) -> None:
        """The last net: a joint the trajectory would take past a position limit stops at it."""
        p = self.position
        out = (p > self.upper) | (p < self.lower)
        if out.any():
            if ((p - self.upper).max() > 1e-9) or ((self.lower - p).max() > 1e-9):
                self.limit_stops += 1  # more than the rounding of a trajectory that ends on the limit
            self.settle(np.flatnonzero(out), np.clip(p, self.lower, self.upper))

    def _update(self, origin: np.ndarray, frame_velocity: np.ndarray) -> bool:
        """One Ruckig step of the state loaded into ``inp``, in a frame that is at ``origin`` at
        the end of the step and moves at ``frame_velocity``; False (state unchanged) on an error."""
        out = self.out
        try:
            self.otg.update(self.inp, out)
        except (ruckig.RuckigError, ValueError):  # ValueError: a result code the binding has no name for
            self.errors += 1
            return False
        self.position = origin + np.array(out.new_position)
        self.velocity = frame_velocity + np.array(out.new_velocity)
        self.acceleration = np.array(out.new_acceleration)
        return True
