"""Joint motion limiters: the last step of the safety layer's command path.

A limiter turns the goal of each tick (a full joint vector, already finite and inside the position
limits) into the next commanded position, within the velocity limit (:meth:`Limiter.set_velocity_limit`,
which the smooth-start ramp scales) and, for the two with an acceleration limit, within that limit;
it can always stop inside the limits (:meth:`Limiter.stop`, the hold path). Three of them:

- :class:`RuckigLimiter` (``limiter: ruckig``, the default): time-optimal, jerk-limited online
  trajectory generation (the ``ruckig`` package; one instance over every joint, each joint
  time-optimal on its own), in the frame of the goal moving at its estimated velocity, so a
  moving goal is tracked without lag.
- :class:`BrakingLimiter` (``limiter: braking``): the braking curve, never past a goal that may stop
  at any moment; it trails a goal faster than a dt by about v^2 / 2a.
- :class:`StepLimiter` (``max_acceleration: 0``): the velocity limit alone.

Each limiter tells after a step whether the goal asked for more than the velocity limit (``fast``)
and whether anything else shaped the command (``limited``). The per-tick work is vectorised over
the joints: no per-joint Python loop; the Ruckig binding takes and gives Python lists.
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
#: a joint whose velocity limit is below this (rad/s or m/s) does not move at all
FROZEN_VELOCITY = 1e-6
#: the goal's velocity is followed up to this fraction of the limit: the rest is the room the joint
#: needs to catch up with it (a frame moving at the limit itself leaves none: Ruckig fails then)
HEADROOM = 0.9
#: the two directions toward the limits (upper, lower), for both at once on (2, n) arrays
UP_DOWN = np.array([[1.0], [-1.0]])


class Limiter:
    """The commanded state of every joint (``position``, ``velocity``) and how the next one is made."""

    def __init__(self, n: int, dt: float):
        self.dt = dt
        self.position = np.zeros(n)
        self.velocity = np.zeros(n)
        self.vmax = np.zeros(n)
        self.goal = np.zeros(n)  # the last goal (after a stop: where it stopped)
        self.fast = False  # the last goal asked for more than the velocity limit
        self.limited = False  # the last command is not the goal for another reason
        self.limit_stops = 0  # steps a joint was stopped at a position limit by the last net
        self.errors = 0  # limiter calls that failed (the joints stopped instead)

    def set_velocity_limit(self, vmax: np.ndarray) -> None:
        self.vmax = np.array(vmax, dtype=float)

    def set_period(self, dt: float) -> None:
        """The time (s) the next steps take (a loop paced by the headset's frames varies it)."""
        self.dt = dt

    def reset(self, position: np.ndarray) -> None:
        """Start again at ``position``, at rest."""
        self.position = np.array(position, dtype=float)
        self.velocity = np.zeros_like(self.position)
        self.goal = self.position.copy()

    def settle(self, joints: np.ndarray, position: np.ndarray) -> None:
        """``joints`` were put at ``position`` by a clamp after this limiter: they continue from
        there, at rest (the workspace box, which stops an arm at its wall)."""
        self.position[joints] = position[joints]
        self.velocity[joints] = 0.0
        self.goal[joints] = position[joints]

    def report(self) -> dict[str, int]:
        return {"limit_stops": self.limit_stops, "limiter_errors": self.errors}

    def step(self, goal: np.ndarray) -> np.ndarray:
        """The next commanded position toward ``goal``."""
        raise NotImplementedError

    def stop(self) -> np.ndarray:
        """The next commanded position of a stop (the hold path): every joint slows to a standstill
        within the limits and stays there."""
        raise NotImplementedError

    def _velocity_limited_step(self, goal: np.ndarray) -> np.ndarray:
        """The step to ``goal`` clipped to the velocity limit (and ``fast`` set)."""
        max_step = self.vmax * self.dt
        step = goal - self.position
        self.fast = bool((np.abs(step) > max_step).any())
        self.goal = goal.copy()
        return np.clip(step, -max_step, max_step) if self.fast else step


class StepLimiter(Limiter):
    """Velocity limit only: each joint's step is clipped to ``vmax * dt`` (it stops at once)."""

    def step(self, goal: np.ndarray) -> np.ndarray:
        step = self._velocity_limited_step(goal)
        self.velocity = step / self.dt
        self.position = self.position + step
        return self.position

    def stop(self) -> np.ndarray:
        self.velocity[:] = 0.0
        self.goal = self.position.copy()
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

    def step(self, goal: np.ndarray) -> np.ndarray:
        a, dt = self.a, self.dt
        limited = self._velocity_limited_step(goal)
        step = goal - self.position
        e = np.abs(step)
        big_e = e / (a * dt * dt)
        m = np.maximum(0.0, np.ceil((-3.0 + np.sqrt(1.0 + 8.0 * big_e)) / 2.0 - 1e-9))
        f = (big_e - m * (m + 1) / 2) / (m + 1)
        v_brake = (m + np.clip(f, 0.0, 1.0)) * a * dt
        v = np.clip(limited / dt, -v_brake, v_brake)
        dv = a * dt
        v = np.clip(v, self.velocity - dv, self.velocity + dv)
        # never move past the goal (the braking curve keeps this rare; it matters at tiny errors)
        v = np.where(np.abs(v * dt) > e, step / dt, v)
        self.limited = bool(np.any(np.abs(v * dt - limited) > 1e-12))
        self.velocity = v
        self.position = self.position + v * dt
        return self.position

    def stop(self) -> np.ndarray:
        dv = self.a * self.dt
        self.velocity = np.sign(self.velocity) * np.maximum(np.abs(self.velocity) - dv, 0.0)
        self.position = self.position + self.velocity * self.dt
        self.goal = self.position.copy()
        return self.position


def stop_distance(v: np.ndarray, acc: np.ndarray, a: float, j: float) -> np.ndarray:
    """An upper bound of how far (toward +) a joint moving at ``v`` with acceleration ``acc``
    still travels before it stands still, braking with deceleration ``a`` and jerk ``j`` (``inf``:
    no jerk limit): its acceleration first ramps down to zero (gaining acc^2/2j of speed), then it
    stops from that speed within v^2/2a + v a/2j (exact for v >= a^2/j, above the truth below)."""
    if math.isinf(j):
        v1 = np.maximum(v, 0.0)
        return v1 * v1 / (2.0 * a)
    up = np.maximum(acc, 0.0)
    ramp = np.maximum(v, 0.0) * up / j + up**3 / (3.0 * j * j)
    v1 = np.maximum(v + up * up / (2.0 * j), 0.0)
    return ramp + v1 * v1 / (2.0 * a) + v1 * a / (2.0 * j)


class RuckigLimiter(Limiter):
    """Ruckig over every joint (``Synchronization.No``: each joint time-optimal on its own), in the
    goal's moving frame.

    Each tick the goal's velocity ``v_t`` is the median of its last three steps over dt (robust to
    a repeated XR frame: a step of zero, then one of two), and Ruckig drives the joint's
    state *relative to the goal moving at that velocity* (position x - goal, velocity v - v_t, same
    acceleration) to rest at the origin, with the velocity limits shifted by ``v_t`` so the absolute
    speed stays within the limit (acceleration and jerk are the same in a frame moving at constant
    velocity). A goal moving at constant velocity is reached in minimal time *where it will be*
    and then followed exactly: no lag, and no backing up for a run-up. ``v_t`` is zero where the
    goal moved faster than the limit (a jump: the joint goes there and stops) and at most
    ``HEADROOM`` of the limit (room to catch up). Each tick starts from the last commanded state, so
    the command is continuous in position, velocity and acceleration, with bounded jerk.

    Position limits: after each step, a joint near a limit whose new state could not stop before
    it (:func:`stop_distance`) takes the step again, from the same state, toward that limit at rest
    (reachable without overshoot, as the state before could stop in time); a last net clips what
    rounding leaves (counted in ``limit_stops`` when more than 1e-9). Inputs are finite by
    construction (the safety layer clips goals to finite limits); a Ruckig error (never seen)
    stops the joints instead (counted in ``errors``).
    """

    def __init__(
        self, lower: np.ndarray, upper: np.ndarray, dt: float, max_acceleration: float, max_jerk: float
    ):
        n = len(lower)
        super().__init__(n, dt)
        self.lower, self.upper = lower, upper
        self.a = max_acceleration
        self.j = max_jerk if max_jerk > 0 else math.inf
        self.rate = 1.0 / dt
        self.otg = ruckig.Ruckig(n, dt)
        self.inp = inp = ruckig.InputParameter(n)
        self.out = ruckig.OutputParameter(n)
        inp.synchronization = ruckig.Synchronization.No
        inp.max_acceleration = [self.a] * n
        inp.max_jerk = [self.j] * n
        inp.target_position = [0.0] * n  # in the goal's frame the target is the origin, at rest
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        self._moving = True  # the last call was a step (position interface), not a stop
        self._bounds = np.stack([upper, lower])
        # stop_distance(v, a) = k2 v^2 + k1 v + k0: the bound at full acceleration, a polynomial
        c = 0.0 if math.isinf(self.j) else self.a * self.a / (2.0 * self.j)
        aj = 0.0 if math.isinf(self.j) else self.a / self.j
        self._stop_poly = (
            1.0 / (2.0 * self.a),
            c / self.a + 1.5 * aj,
            c * c / (2.0 * self.a) + c * aj / 2 + aj**2 * self.a / 3,
        )
        self.set_velocity_limit(np.full(n, MIN_VELOCITY))
        self.reset(np.zeros(n))

    def set_period(self, dt: float) -> None:
        super().set_period(dt)
        self.rate = 1.0 / dt
        self.otg.delta_time = dt
        self._max_step = self.vmax * dt
        self._step_zone()

    # the commanded acceleration lives in Ruckig's input (the step after one starts from it)
    @property
    def acceleration(self) -> np.ndarray:
        return np.array(self.inp.current_acceleration)

    @acceleration.setter
    def acceleration(self, value: np.ndarray) -> None:
        self.inp.current_acceleration = np.asarray(value, dtype=float).tolist()

    def set_velocity_limit(self, vmax: np.ndarray) -> None:
        # a joint that may not move (velocity_scale 0, a zero limit) is left out of Ruckig: it stays
        self._frozen = np.asarray(vmax) < FROZEN_VELOCITY
        self._any_frozen = bool(self._frozen.any())
        self.inp.enabled = (~self._frozen).tolist()
        self.vmax = np.maximum(vmax, MIN_VELOCITY)
        self._neg_vmax = -self.vmax
        self._rows = np.stack([np.zeros_like(self.vmax), self.vmax, self._neg_vmax])
        self._max_step = self.vmax * self.dt
        self._follow = HEADROOM * self.vmax  # the fastest goal velocity followed
        self._neg_follow = -self._follow
        # a joint closer to a limit than 1.5 stops from full speed at full acceleration (plus the
        # step it may make) before a step is checked after it
        self._stop_zone = 1.5 * stop_distance(self.vmax, np.full_like(self.vmax, self.a), self.a, self.j)
        self._step_zone()

    def _step_zone(self) -> None:
        zone = self._stop_zone + self._max_step
        self._inner_lo, self._inner_hi = self.lower + zone, self.upper - zone

    def reset(self, position: np.ndarray) -> None:
        super().reset(position)
        self.acceleration = np.zeros_like(self.position)
        self._s1 = np.zeros_like(self.position)
        self._s2 = np.zeros_like(self.position)

    def settle(self, joints: np.ndarray, position: np.ndarray) -> None:
        super().settle(joints, position)
        self._s1[joints] = 0.0
        self._s2[joints] = 0.0
        acc = self.acceleration
        acc[joints] = 0.0
        self.acceleration = acc

    def step(self, goal: np.ndarray) -> np.ndarray:
        # (np.count_nonzero for .any() and minimum/maximum for clip: a fraction of their call cost)
        s = goal - self.goal  # the goal's step: v_t dt
        jump = np.abs(s) > self._max_step
        self.fast = bool(np.count_nonzero(jump))
        if self.fast:  # faster than the joint may move: not a motion to follow
            s[jump] = 0.0
        # the median of the last three steps: a repeated XR frame (a step of zero, then one of two)
        # leaves it unchanged; a motion's estimate follows one tick late
        s1, s2 = self._s1, self._s2
        if self.fast:
            s1[jump] = 0.0
            s2[jump] = 0.0
        self._s1, self._s2 = s, s1
        s = np.maximum(np.minimum(s, s1), np.minimum(np.maximum(s, s1), s2))
        v_t = np.minimum(np.maximum(s * self.rate, self._neg_follow), self._follow)
        self.goal = goal.copy()
        if not self._moving:
            self.inp.control_interface = ruckig.ControlInterface.Position
            self._moving = True
        p = self.position
        if not np.count_nonzero((p < self._inner_lo) | (p > self._inner_hi)):  # far from every limit
            if not self._track(goal, v_t):
                return self.stop()
            return self.position
        before = p, self.velocity, self.inp.current_acceleration
        if not self._track(goal, v_t):
            return self.stop()
        late = self._cannot_stop_inside()
        if late is not None:  # those joints go for the limit they head to, at rest, from the last state
            self.position, self.velocity, self.inp.current_acceleration = before
            heading = ~np.isnan(late)
            v_t[heading] = 0.0
            if not self._track(np.where(heading, late, goal), v_t):
                return self.stop()
        self._keep_inside()
        return self.position

    def _track(self, goal: np.ndarray, v_t: np.ndarray) -> bool:
        """One step toward ``goal`` moving at ``v_t``, in its frame (False on a Ruckig error)."""
        inp = self.inp
        # the goal is where the joint should be at the end of this step; at its start the moving
        # frame was v_t dt behind: the current state is compared with the goal there
        inp.current_position = (self.position - goal + v_t * self.dt).tolist()
        rows = self._rows  # velocity, vmax, -vmax: shifted by v_t in one call
        rows[0] = self.velocity
        inp.current_velocity, inp.max_velocity, inp.min_velocity = (rows - v_t).tolist()
        return self._update(goal, v_t)

    def _cannot_stop_inside(self) -> np.ndarray | None:
        """For each joint whose new state could no longer stop before a position limit, that limit
        (NaN for the others); None when there is none. A quick bound (the stop from the speed at
        full acceleration fits the nearer limit, or the joint is at rest) usually settles it."""
        p, v, acc = self.position, self.velocity, self.acceleration
        k2, k1, k0 = self._stop_poly
        speed = np.abs(v)
        room = (self._bounds - p) * UP_DOWN  # (2, n): to the upper limit, to the lower one
        fits = ((k2 * speed + k1) * speed + k0 <= room.min(axis=0)) | ((v == 0) & (acc == 0))
        if fits.all():
            return None
        late = stop_distance(v * UP_DOWN, acc * UP_DOWN, self.a, self.j) > room  # both ways at once
        if not np.count_nonzero(late):
            return None
        return np.where(late[0], self.upper, np.where(late[1], self.lower, np.nan))

    def stop(self) -> np.ndarray:
        self.goal = self.position.copy()
        self.limited = True
        self._s1[:] = 0.0  # the goal's motion is estimated afresh after a stop
        self._s2[:] = 0.0
        if not (self.velocity.any() or self.acceleration.any()):  # standing still: stays exactly
            return self.position
        inp = self.inp
        if self._moving:
            inp.control_interface = ruckig.ControlInterface.Velocity
            self._moving = False
        inp.current_position = self.position.tolist()
        inp.current_velocity = self.velocity.tolist()
        inp.max_velocity = self.vmax.tolist()
        inp.min_velocity = self._neg_vmax.tolist()
        zero = np.zeros_like(self.position)
        if not self._update(zero, zero):  # cannot happen with a finite state: then stay where it is
            self.velocity[:] = 0.0
            self.acceleration = zero
        acc = self.acceleration
        still = (np.abs(self.velocity) < 1e-9) & (np.abs(acc) < 1e-6)
        if still.any():  # the rounding residue of a finished stop: at rest, exactly
            self.velocity[still] = 0.0
            acc[still] = 0.0
            self.acceleration = acc
        self._keep_inside()
        self.goal = self.position.copy()
        return self.position

    def _keep_inside(self) -> None:
        """The last net: a joint the trajectory would take past a position limit stops at it."""
        p = self.position
        out = (p > self.upper) | (p < self.lower)
        if np.count_nonzero(out):
            if ((p - self.upper).max() > 1e-9) or ((self.lower - p).max() > 1e-9):
                self.limit_stops += 1  # more than the rounding of a trajectory that ends on the limit
            self.settle(np.flatnonzero(out), np.clip(p, self.lower, self.upper))

    def _update(self, origin: np.ndarray, frame_velocity: np.ndarray) -> bool:
        """One Ruckig step of the state loaded into ``inp``, in a frame that is at ``origin`` at
        the end of the step and moves at ``frame_velocity``; False (state unchanged) on an error.
        The new acceleration stays in ``inp`` (frame-independent), the step after starts from it."""
        out = self.out
        try:
            result = self.otg.update(self.inp, out)
        except (ruckig.RuckigError, ValueError):  # ValueError: a result code the binding has no name for
            self.errors += 1
            return False
        self.limited = result != ruckig.Result.Finished  # not on the (moving) goal within this step
        out.pass_to_input(self.inp)
        before = self.position
        self.position = origin + np.array(out.new_position)
        self.velocity = frame_velocity + np.array(out.new_velocity)
        if self._any_frozen:  # Ruckig leaves a disabled joint's output at zero: it stays where it is
            frozen = self._frozen
            self.position[frozen] = before[frozen]
            self.velocity[frozen] = 0.0
        return True
