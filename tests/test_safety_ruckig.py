"""Safety layer, the Ruckig limiter: limits never exceeded, a stop always feasible, no lag, and
nothing non-finite or absurd ever reaches Ruckig."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.limits import REACH, RuckigLimiter
from xrtk.safety import SafetyLayer, SafetySettings
from xrtk.types import RobotCommand, RobotDescription, RobotState

RATE = 90.0
DT = 1.0 / RATE
A, J = 20.0, 1000.0
TOL = 1e-6  # relative slack on the limits: the output's finite differences carry rounding only


def desc(n=3, vmax=2.0, lo=-1.0, hi=1.0):
    names = tuple(f"j{i}" for i in range(n))
    return RobotDescription("toy", names, np.full(n, lo), np.full(n, hi), np.full(n, vmax))


def state(q):
    q = np.asarray(q, float)
    return RobotState(tuple(f"j{i}" for i in range(len(q))), q.copy(), np.zeros_like(q))


def layer(start=None, **kw):
    d = kw.pop("description", None) or desc()
    s = SafetySettings(**{"ramp_s": 0.0, "max_acceleration": A, "max_jerk": J, **kw})
    lay = SafetyLayer(s, d, RATE)
    lay.start(state(np.zeros(len(d.joint_names)) if start is None else start))
    return lay


def feed(lay, targets, holds=None):
    """Apply each target vector (a hold where ``holds[k]``); the safe targets (ticks, n)."""
    n = len(lay.desc.joint_names)
    st = state(np.zeros(n))
    out = []
    for k, t in enumerate(targets):
        cmd = RobotCommand(st.joint_names, np.array(t, float), hold=bool(holds is not None and holds[k]))
        lay.apply(cmd, st)
        out.append(cmd.position.copy())
    return np.array(out)


def derivatives(x, start):
    """Velocity, acceleration and jerk of a sampled sequence that starts at rest at ``start``."""
    x = np.vstack([start, start, start, x])
    v = np.diff(x, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    return v, a, j


def assert_within(x, start, vmax, a=A, j=J):
    v, acc, jerk = derivatives(x, start)
    assert np.abs(v).max() <= vmax * (1 + TOL) + 1e-9
    assert np.abs(acc).max() <= a * (1 + TOL) + 1e-6
    if j:
        assert np.abs(jerk).max() <= j * (1 + TOL) + 1e-3


def random_targets(rng, ticks, n, lo=-0.9, hi=0.9):
    """A mix of what control modes send: smooth motion, jumps, repeated frames, NaN (no new target)."""
    t = np.zeros((ticks, n))
    q = rng.uniform(lo, hi, n)
    v = np.zeros(n)
    for k in range(ticks):
        r = rng.random()
        if r < 0.03:
            q = rng.uniform(lo, hi, n)  # a jump (a new clutch, a resync)
        elif r < 0.15:
            pass  # a repeated XR frame: no motion this tick
        else:
            v = np.clip(v + rng.normal(0, 0.3, n), -1.5, 1.5)
            q = np.clip(q + v * DT, lo, hi)
        t[k] = q
        if rng.random() < 0.05:
            t[k, rng.integers(n)] = np.nan
    return t


@pytest.mark.parametrize("seed", range(6))
def test_limits_never_exceeded_on_random_targets_with_holds(seed):
    rng = np.random.default_rng(seed)
    jerk = [J, 0.0][seed % 2]  # 0: acceleration-limited only
    lay = layer(max_jerk=jerk)
    targets = random_targets(rng, 1500, 3)
    holds = np.zeros(len(targets), bool)
    for k in rng.integers(0, len(targets) - 30, 8):  # e-stops of 5..30 ticks
        holds[k : k + rng.integers(5, 30)] = True
    out = feed(lay, targets, holds)
    assert np.isfinite(out).all()
    assert_within(out, np.zeros(3), 2.0, j=jerk)
    assert (out >= -1.0).all() and (out <= 1.0).all()
    rep = lay.report()
    assert rep["limiter_errors"] == 0 and rep["limit_stops"] == 0
    assert rep["acceleration_clamps"] > 0 and rep["holds"] == holds.sum()


@pytest.mark.parametrize("seed", range(4))
def test_position_limits_hold_with_targets_at_and_near_them(seed):
    """A gripper's life: targets at both limits and close to them, moving and jumping."""
    rng = np.random.default_rng(100 + seed)
    lay = layer(description=desc(n=2, vmax=0.5, lo=0.0, hi=0.04))
    targets = random_targets(rng, 1500, 2, lo=-0.01, hi=0.05)  # beyond the limits too: clipped
    out = feed(lay, targets)
    assert (out >= 0.0).all() and (out <= 0.04).all()
    assert_within(out, np.zeros(2), 0.5)
    assert lay.report()["limit_stops"] == 0  # the moving target's stop always fitted: no net needed


def test_stop_is_always_feasible_after_any_history():
    """After a random history, a hold brings every joint to rest within the limits, fast, and it stays."""
    rng = np.random.default_rng(7)
    vmax = 2.0
    # from full speed while still accelerating: ramp the acceleration down, brake, ramp back
    longest = int(np.ceil((2 * A / J + (vmax + A * A / (2 * J)) / A) / DT)) + 2
    for trial in range(20):
        lay = layer()
        history = random_targets(rng, int(rng.integers(20, 200)), 3)
        before = feed(lay, history)
        during = feed(lay, np.full((longest + 20, 3), np.nan), holds=np.ones(longest + 20, bool))
        x = np.vstack([before, during])
        assert_within(x, np.zeros(3), vmax)
        rest = during[longest:]
        assert np.all(rest == rest[0]), f"trial {trial}: still moving {longest} ticks into the hold"
        after = feed(lay, np.full((10, 3), np.nan))  # after the hold, "no new target" stays put
        np.testing.assert_array_equal(after, np.broadcast_to(rest[0], after.shape))


def test_no_lag_on_a_target_moving_at_constant_velocity():
    v = 0.8  # rad/s, below the 2 rad/s limit, far above a dt (0.22 rad/s)
    k = np.arange(1, 181)
    goal = np.stack([-0.7 + v * k * DT, np.zeros_like(k, dtype=float), 0.6 - 0.5 * v * k * DT], axis=1)
    start = goal[0] - [v * DT, 0.0, -0.5 * v * DT]  # the target sets off from where the joints are
    out = feed(layer(start), goal)
    err = np.abs(out - goal)[45:]  # settled half a second after the target set off
    braking = feed(layer(start, limiter="braking"), goal)
    lag_braking = np.abs(braking - goal)[45:, 0].mean()
    assert lag_braking > 0.5 * v * v / (2 * A)  # the braking curve trails by about v^2 / 2a
    assert err.max() < 1e-6  # Ruckig: on the target, not behind it
    v_out = np.diff(out[:, 0]) / DT
    assert (v_out >= -1e-12).all()  # it never backs up for a run-up


def test_no_lag_on_a_sine_within_the_limits():
    k = np.arange(270)
    goal = np.stack([0.3 * np.sin(2 * np.pi * 0.5 * k * DT)] * 3, axis=1)  # peak 0.94 rad/s, 3 rad/s^2
    out = feed(layer(), goal)
    err = np.abs(out - goal)[90:, 0]
    braking = np.abs(feed(layer(limiter="braking"), goal) - goal)[90:, 0]
    assert err.max() < 0.2 * braking.max()
    assert err.mean() < 0.05 * braking.mean()


def test_a_target_that_stops_dead_overshoots_once_then_sits_on_it():
    """The price of no lag: a target that stops at once is passed by its stopping distance, then
    reached from the other side without ringing."""
    v = 1.0
    moving = [[min(0.5, v * DT * k), 0.0, 0.0] for k in range(1, 60)]
    out = feed(layer(), moving + [[0.5, 0.0, 0.0]] * 120)
    x = out[:, 0]
    assert x.max() - 0.5 <= v * v / (2 * A) + v * A / (2 * J) + 1e-9  # at most the stopping distance
    assert x[-1] == pytest.approx(0.5, abs=1e-9)
    dx = np.diff(x[np.argmax(x) :])
    assert (dx <= 1e-12).all()  # after the peak it only comes back: one overshoot, no ringing
    assert_within(out, np.zeros(3), 2.0)


def test_smooth_start_ramp_scales_the_velocity_limit():
    lay = layer(ramp_s=0.5)
    out = feed(lay, [[0.8, -0.8, 0.0]] * 90)
    speed = np.abs(np.diff(np.vstack([[0, 0, 0], out]), axis=0)[:, 0]) / DT
    ramp = np.minimum(1.0, np.arange(1, 91) * DT / 0.5)
    assert (speed <= 2.0 * ramp * (1 + TOL) + 1e-9).all()
    assert lay.report()["ramp_clamps"] > 0


class Guard:
    """Stands in for the Ruckig object: every input it is given must be finite and moderate."""

    def __init__(self, otg, inp):
        self.otg, self.inp, self.calls = otg, inp, 0

    def update(self, inp, out):
        self.calls += 1
        for name in (
            "current_position",
            "current_velocity",
            "current_acceleration",
            "max_velocity",
            "min_velocity",
            "max_acceleration",
            "target_position",
            "target_velocity",
        ):
            x = np.asarray(getattr(inp, name), float)
            assert np.isfinite(x).all() and (np.abs(x) <= 4 * REACH).all(), (name, x)
        return self.otg.update(inp, out)


@pytest.mark.parametrize("description", ["finite", "infinite", "nan"])
def test_non_finite_and_absurd_inputs_never_reach_ruckig(description):
    d = {
        "finite": desc(),
        "infinite": desc(vmax=np.inf, lo=-np.inf, hi=np.inf),
        "nan": desc(vmax=np.nan, lo=np.nan, hi=np.nan),
    }[description]
    lay = SafetyLayer(SafetySettings(ramp_s=0.0), d, RATE)
    lim = lay.limiter
    assert isinstance(lim, RuckigLimiter)
    guard = Guard(lim.otg, lim.inp)
    lim.otg = guard  # type: ignore[assignment]
    lay.start(state([np.nan, np.inf, 0.0]))  # a broken joint reading at start
    bad = [np.nan, np.inf, -np.inf, 1e300, -1e300, 1e20, 5e-324]
    rng = np.random.default_rng(3)
    out = []
    for k in range(300):
        t = rng.uniform(-0.5, 0.5, 3)
        t[rng.integers(3)] = bad[k % len(bad)]
        cmd = RobotCommand(d.joint_names, t, hold=k % 50 == 49)
        lay.apply(cmd, state(np.zeros(3)))
        out.append(cmd.position.copy())
    out = np.array(out)
    assert guard.calls >= 294 and np.isfinite(out).all()  # every tick but a hold standing still
    assert (np.abs(out) <= REACH).all()
    rep = lay.report()
    assert rep["non_finite_targets"] == sum(np.isinf(bad[k % len(bad)]) for k in range(300))
    assert rep["limiter_errors"] == 0


def test_a_ruckig_error_stops_the_joints_and_is_counted():
    lay = layer()
    before = feed(lay, [[0.01 * k, 0.0, 0.0] for k in range(1, 30)])

    class Failing:
        def __init__(self, otg):
            self.otg, self.fail = otg, True

        def update(self, inp, out):
            if self.fail and inp.control_interface.name == "Position":
                import ruckig

                raise ruckig.RuckigError("injected")
            return self.otg.update(inp, out)

    lay.limiter.otg = Failing(lay.limiter.otg)  # type: ignore[attr-defined]
    out = feed(lay, [[0.5, 0.0, 0.0]] * 40)
    assert lay.report()["limiter_errors"] == 40
    assert np.all(out[-5:] == out[-1])  # stopped, within the limits
    assert_within(np.vstack([before, out]), np.zeros(3), 2.0)


def test_a_varying_period_keeps_the_limits_in_real_time():
    """A loop paced by the headset's frames passes each tick's dt: velocity, acceleration and jerk
    hold in real time (divided differences over the actual sample times), and a stall earns no
    longer step than twice the nominal period. (The braking curve is a fixed-period scheme: its
    acceleration bound holds per tick at a constant period only.)"""
    rng = np.random.default_rng(11)
    lay = layer()
    st = state(np.zeros(3))
    dts = rng.uniform(0.6, 1.6, 900) * DT
    dts[::97] = 0.5  # stalls: the step is capped at 2 dt
    targets = random_targets(rng, 900, 3)
    out = []
    for t, dt in zip(targets, dts):
        cmd = RobotCommand(st.joint_names, np.array(t, float))
        lay.apply(cmd, st, dt)
        out.append(cmd.position.copy())
    used = np.minimum(np.maximum(dts, 0.5 * DT), 2 * DT)
    times = np.concatenate([[-2 * DT, -DT, 0.0], np.cumsum(used)])
    x = np.vstack([np.zeros((3, 3)), out])
    d1 = np.diff(x, axis=0) / np.diff(times)[:, None]  # divided differences
    d2 = np.diff(d1, axis=0) / ((times[2:] - times[:-2]) / 2)[:, None]
    d3 = np.diff(d2, axis=0) / ((times[3:] - times[:-3]) / 3)[:, None]
    assert np.abs(d1).max() <= 2.0 * (1 + TOL) + 1e-9
    assert np.abs(d2).max() <= A * (1 + TOL) + 1e-6
    assert np.abs(d3).max() <= J * (1 + TOL) + 1e-3
    assert lay.report()["limit_stops"] == 0


def test_a_joint_that_may_not_move_stays_and_the_others_move():
    d = RobotDescription(
        "toy", ("j0", "j1", "j2"), np.full(3, -1.0), np.full(3, 1.0), np.array([2.0, 0.0, 2.0])
    )
    lay = layer(description=d)
    out = feed(lay, [[0.5, 0.5, -0.5]] * 90)
    assert (out[:, 1] == 0.0).all()  # a zero velocity limit: never moves
    assert out[-1, 0] == pytest.approx(0.5) and out[-1, 2] == pytest.approx(-0.5)
    assert lay.report()["limiter_errors"] == 0
    still = layer(velocity_scale=0.0)
    assert (feed(still, [[0.5, -0.5, 0.2]] * 30) == 0.0).all() and still.report()["limiter_errors"] == 0
