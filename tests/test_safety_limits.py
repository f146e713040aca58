"""Safety layer, command path: NaN fill, hold, position / velocity / acceleration limits, smooth start."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.loop import gate_settings
from xrtk.operator import OperatorGate
from xrtk.safety import SafetyLayer, SafetySettings
from xrtk.types import ControllerState, RobotCommand, RobotDescription, RobotState, XRFrame

RATE = 100.0
DT = 1.0 / RATE


def desc(n=2, vmax=1.0):
    names = tuple(f"j{i}" for i in range(n))
    return RobotDescription("toy", names, np.full(n, -1.0), np.full(n, 1.0), np.full(n, vmax))


def state(q):
    q = np.asarray(q, float)
    return RobotState(tuple(f"j{i}" for i in range(len(q))), q.copy(), np.zeros_like(q))


def run(layer, targets, start=(0.0, 0.0)):
    """Feed a sequence of target vectors; return the safe targets (ticks, n)."""
    st = state(start)
    layer.start(st)
    out = []
    for t in targets:
        cmd = RobotCommand(st.joint_names, np.array(t, float))
        layer.apply(cmd, st)
        out.append(cmd.position.copy())
    return np.array(out)


def test_nan_means_keep_previous_target_and_hold_freezes():
    layer = SafetyLayer(SafetySettings(ramp_s=0.0, max_acceleration=0.0), desc(), RATE)
    out = run(layer, [[0.005, 0.005], [np.nan, 0.008], [np.nan, np.nan]])
    np.testing.assert_allclose(out[1], [0.005, 0.008])
    np.testing.assert_allclose(out[2], [0.005, 0.008])
    cmd = RobotCommand(("j0", "j1"), np.array([0.5, 0.5]), base_velocity=np.array([0.3, 0.0, 0.1]), hold=True)
    layer.apply(cmd, state([0, 0]))
    np.testing.assert_allclose(cmd.position, [0.005, 0.008])
    np.testing.assert_allclose(cmd.base_velocity, 0.0)
    assert layer.report()["holds"] == 1


def test_position_limits_with_margin():
    layer = SafetyLayer(
        SafetySettings(ramp_s=0.0, max_acceleration=0.0, position_margin=0.1), desc(vmax=1000.0), RATE
    )
    out = run(layer, [[5.0, -5.0], [0.2, -0.95]])
    np.testing.assert_allclose(out[0], [0.9, -0.9])
    np.testing.assert_allclose(out[1], [0.2, -0.9])
    assert layer.report()["position_clamps"] == 2


def test_velocity_limit_per_tick_and_scale():
    layer = SafetyLayer(
        SafetySettings(ramp_s=0.0, max_acceleration=0.0, velocity_scale=0.5), desc(vmax=2.0), RATE
    )
    out = run(layer, [[0.9, -0.9]] * 200)
    steps = np.abs(np.diff(np.vstack([[0, 0], out]), axis=0))
    assert steps.max() == pytest.approx(0.5 * 2.0 * DT)  # 1 rad/s at 100 Hz: 10 mrad per tick
    np.testing.assert_allclose(out[-1], [0.9, -0.9])  # and it gets there
    assert layer.report()["velocity_clamps"] in (89, 90)  # 0.9 rad at 10 mrad per tick (last step may fit)


def test_smooth_start_ramps_from_measured_state():
    layer = SafetyLayer(SafetySettings(ramp_s=0.5, max_acceleration=0.0), desc(vmax=1.0), RATE)
    out = run(layer, [[0.8, 0.3]] * 120, start=(0.2, 0.3))
    assert out[0, 0] == pytest.approx(0.2 + 1.0 * DT * (1 / 50))  # first step: 1/50 of full speed
    speed = np.abs(np.diff(out[:, 0])) / DT
    assert np.all(np.diff(speed[:45]) > 0)  # speed grows tick by tick during the ramp
    assert speed[60] == pytest.approx(1.0)  # full speed after ramp_s
    assert out[0, 1] == pytest.approx(0.3)  # a joint already at its target stays put
    rep = layer.report()
    assert rep["ramp_clamps"] > 0 and rep["velocity_clamps"] >= rep["ramp_clamps"]
    layer.start(state([0.0, 0.0]))  # a restart ramps again
    cmd = RobotCommand(("j0", "j1"), np.array([0.5, 0.5]))
    layer.apply(cmd, state([0, 0]))
    assert abs(cmd.position[0]) < 1.0 * DT / 10


def test_braking_limiter_no_overshoot_when_target_stops():
    """The braking curve (``limiter: braking``): a target that moves fast, then stops dead: the
    command decelerates onto it, never past it, no ringing (the Ruckig limiter's version of this
    case is in test_safety_ruckig.py: it overshoots by the stopping distance instead of lagging)."""
    a = 4.0
    layer = SafetyLayer(
        SafetySettings(ramp_s=0.0, max_acceleration=a, limiter="braking"), desc(vmax=2.0), RATE
    )
    moving = [[min(0.5, 0.02 * k), 0.0] for k in range(1, 26)]  # 2 rad/s ramp to 0.5, then still
    out = run(layer, moving + [[0.5, 0.0]] * 200)
    x = out[:, 0]
    v = np.diff(np.concatenate([[0.0], x])) / DT
    assert np.max(x) <= 0.5 + 1e-9  # never past the target
    assert np.all(np.abs(np.diff(v)) <= a * DT + 1e-9)  # acceleration bounded every tick
    assert x[-1] == pytest.approx(0.5, abs=1e-9)
    tail = x[np.argmax(x >= 0.5 - 1e-9) :]
    assert np.all(tail == pytest.approx(0.5, abs=1e-9))  # once there, it stays (no ringing)
    assert layer.report()["acceleration_clamps"] > 0


@pytest.mark.parametrize("limiter", ["braking", "ruckig"])
def test_acceleration_limit_step_target_reversal(limiter):
    """A step there and back: bounded acceleration, no undershoot on the way back, settles on it."""
    a = 5.0
    layer = SafetyLayer(SafetySettings(ramp_s=0.0, max_acceleration=a, limiter=limiter), desc(vmax=1.0), RATE)
    out = run(layer, [[0.6, 0.0]] * 40 + [[0.0, 0.0]] * 200)
    x = out[:, 0]
    v = np.diff(np.concatenate([[0.0], x])) / DT
    assert np.all(np.abs(np.diff(v)) <= a * DT + 1e-9)
    assert np.min(x) >= -1e-9  # comes back to 0 without undershooting
    assert x[-1] == pytest.approx(0.0, abs=1e-9)


def test_disabled_passes_everything_but_fills_nan():
    layer = SafetyLayer(SafetySettings(enabled=False), desc(), RATE)
    out = run(layer, [[5.0, np.nan]])
    np.testing.assert_allclose(out[0], [5.0, 0.0])


def test_disabled_layer_means_no_watchdog_and_no_estop_at_the_gate():
    gate = OperatorGate(gate_settings(SafetySettings(enabled=False)), clock=lambda: 10**12)
    pressed = XRFrame(left=ControllerState(menu=True), recv_ns=0)  # 1000 s old, e-stop button held
    assert gate.step(pressed).reason == "ok" and not gate.estopped
    assert SafetySettings(enabled=False).claimed_buttons() == []


@pytest.mark.parametrize(
    "bad",
    [
        {"estop_button": "left.nose"},
        {"limiter": "bang-bang"},
        {"max_jerk": -1.0},
        {"workspace_min": (0, 0, 0)},
        {"workspace_min": (0, 0, 0), "workspace_max": (1, -1, 1)},
    ],
)
def test_settings_validation(bad):
    with pytest.raises(ValueError):
        SafetySettings(**bad)
