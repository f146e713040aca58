"""Safety layer, stops: the emergency-stop button (latched, re-armed), the XR watchdog, the workspace box."""

from __future__ import annotations

import time

import fakes
import numpy as np
import pytest

from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.hookspecs import Kind
from xrtk.loop import ControlLoop
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.robots.models import get_scene
from xrtk.safety import ForwardKinematics, SafetyLayer, SafetySettings
from xrtk.types import RobotCommand, RobotState

PIPE = """\
rate_hz: 100
xr: {type: synthetic}
robot: {type: fake-robot, joints: 3}
control:
  - {type: sine, joint: j0}
safety: {ramp_s: 0.0, estop_button: right.secondary, rearm_button: right.primary}
"""


class ScriptedXR:
    """Replaces the synthetic source's ``latest()``: fresh frames with the buttons the test sets."""

    def __init__(self):
        self.op = SyntheticOperator(SyntheticSettings())
        self.t = 0.0
        self.buttons: dict[str, bool] = {}
        self.grip = 0.0
        self.age_s = 0.0

    def latest(self):
        self.t += 0.01
        f = self.op.frame_at(self.t)
        for side in ("left", "right"):
            c = f.controller(side)
            c.grip = self.grip
            for name in ("primary", "secondary", "menu", "axis_click"):
                setattr(c, name, self.buttons.get(f"{side}.{name}", False))
        f.recv_ns = time.monotonic_ns() - int(self.age_s * 1e9)
        return f


@pytest.fixture
def loop(fake_registry):
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=PIPE))
    xr = ScriptedXR()
    pipe.xr.latest = xr.latest  # type: ignore[method-assign]
    lp = ControlLoop(pipe)
    lp.connect()
    lp.xr_script = xr  # type: ignore[attr-defined]
    yield lp
    lp.close()


def ticks(lp, n):
    for _ in range(n):
        lp.tick()


def assert_stopped_within_limits(writes, last, s, rate=100.0, still=5):
    """The robot's last ``last`` commands (after the ones before them) keep the acceleration and
    jerk limits and end standing still for ``still`` ticks; the position it holds."""
    x = np.array(writes)
    v = np.diff(x, axis=0) * rate
    a = np.diff(v, axis=0) * rate
    j = np.diff(a, axis=0) * rate
    assert np.abs(a[-last:]).max() <= s.max_acceleration * (1 + 1e-6)
    assert np.abs(j[-last:]).max() <= s.max_jerk * (1 + 1e-6)
    assert np.abs(v[-last]).max() > 0.1  # it was moving when the stop began (a real test of the stop)
    np.testing.assert_array_equal(x[-still:], np.broadcast_to(x[-1], x[-still:].shape))
    return x[-1].copy()


def test_estop_latches_holds_and_rearms_only_after_release_with_grips_open(loop):
    xr, mode, robot = loop.xr_script, loop.p.modes[0], loop.p.robot
    ticks(loop, 20)
    assert mode.updates == 20
    xr.buttons["right.secondary"] = True  # e-stop pressed
    ticks(loop, 3)
    assert mode.resets == 1 and mode.none_frames == 3  # modes see no frame and forget their clutch
    xr.buttons["right.secondary"] = False  # released: still latched
    ticks(loop, 20)
    held = assert_stopped_within_limits(robot.writes, 23, loop.safety.settings)  # not at once: within limits
    xr.grip = 1.0
    xr.buttons["right.primary"] = True  # re-arm while a grip is held: refused
    ticks(loop, 3)
    xr.buttons["right.primary"] = False
    ticks(loop, 2)
    assert loop.gate.estopped
    xr.grip = 0.0
    xr.buttons["right.primary"] = True  # grips open, e-stop released: re-armed on this press
    ticks(loop, 2)
    assert not loop.gate.estopped
    ticks(loop, 20)
    assert not np.array_equal(robot.q, held)  # moving again
    rep = loop.gate.report()
    assert rep["estops"] == 1 and rep["estop_ticks"] == 28 and rep["watchdog_holds"] == 0
    assert rep["stale_ticks"] == 0  # e-stop ticks are not "stale XR" ticks
    assert loop.safety.report()["holds"] == 28  # the e-stop reached the safety layer as a hold


def test_estop_button_held_through_rearm_press_stays_latched(loop):
    xr = loop.xr_script
    xr.buttons["right.secondary"] = True
    ticks(loop, 2)
    xr.buttons["right.primary"] = True  # e-stop still pressed: no re-arm
    ticks(loop, 3)
    assert loop.gate.estopped


def test_a_latched_estop_holds_while_tracking_is_stale_and_after_it_returns(loop):
    xr = loop.xr_script
    ticks(loop, 5)
    xr.buttons["right.secondary"] = True
    ticks(loop, 1)
    xr.buttons["right.secondary"] = False
    xr.age_s = 0.5  # the link drops while e-stopped: still a hold, not just "no new target"
    ticks(loop, 4)
    assert loop.gate.estopped and loop.tick_input.reason == "stale"
    xr.age_s = 0.0
    ticks(loop, 3)
    assert loop.tick_input.reason == "estop" and loop.safety.report()["holds"] == 8


def test_watchdog_stale_frames_hold_and_reset_modes_then_resume(loop):
    xr, mode, robot = loop.xr_script, loop.p.modes[0], loop.p.robot
    ticks(loop, 10)
    xr.age_s = 0.5  # older than max_xr_age_s = 0.1
    ticks(loop, 25)  # no new target: the joint settles on the last one within the limits, then stays
    assert_stopped_within_limits(robot.writes, 25, loop.safety.settings)
    assert mode.resets == 1 and mode.none_frames == 25 and loop.gate.report()["stale_ticks"] == 25
    xr.age_s = 0.0
    ticks(loop, 10)
    assert mode.updates == 20
    assert loop.gate.report()["watchdog_holds"] == 1


# -- the end-effector workspace box --------------------------------------------------------------


@pytest.fixture(scope="module")
def ur():
    scene = get_scene("dual_ur5e")
    d = scene.description
    fk = ForwardKinematics(d, ["left_ee", "right_ee"])
    return scene, d, fk


def test_forward_kinematics_of_home(ur):
    scene, _, fk = ur
    p = fk(scene.home_vector())
    assert p[0, 1] > 0.2 and p[1, 1] < -0.2  # left arm on +y, right on -y
    np.testing.assert_allclose(p[0, [0, 2]], p[1, [0, 2]], atol=1e-6)


def test_workspace_box_stops_the_arm_at_the_wall(ur):
    scene, d, fk = ur
    home = scene.home_vector()
    p0 = fk(home)
    lo = np.minimum(p0[0], p0[1]) - 0.05
    hi = np.maximum(p0[0], p0[1]) + 0.05
    hi[2] = p0[0, 2] + 0.02  # a ceiling 2 cm above the tools
    s = SafetySettings(ramp_s=0.0, workspace_min=tuple(lo), workspace_max=tuple(hi))
    layer = SafetyLayer(s, d, 100.0)
    st = RobotState(d.joint_names, home.copy(), np.zeros(len(home)))
    layer.start(st)
    lift = d.index("left_shoulder_lift_joint")
    target = home.copy()
    target[lift] -= 0.3  # raises the left tool well above the ceiling
    target[d.index("right_elbow_joint")] += 0.01  # a small move inside the box, untouched
    for _ in range(60):
        cmd = RobotCommand(d.joint_names, target.copy())
        layer.apply(cmd, st)
        p = fk(cmd.position)
        assert p[:, 2].max() <= hi[2] + 1e-3
    assert p[0, 2] == pytest.approx(hi[2], abs=2e-3)  # it got to the ceiling and stopped there
    assert cmd.position[d.index("right_elbow_joint")] == pytest.approx(target[d.index("right_elbow_joint")])
    assert layer.report()["workspace_clamps"] > 0
    # moving back down is allowed at once
    cmd = RobotCommand(d.joint_names, home.copy())
    layer.apply(cmd, st)
    assert fk(cmd.position)[0, 2] < p[0, 2]


def test_workspace_outside_already_may_only_return(ur):
    scene, d, fk = ur
    home = scene.home_vector()
    p0 = fk(home)
    hi = p0.max(axis=0) + 0.05
    hi[2] = p0[0, 2] - 0.05  # both tools start 5 cm above the ceiling
    s = SafetySettings(ramp_s=0.0, workspace_min=tuple(p0.min(axis=0) - 0.1), workspace_max=tuple(hi))
    layer = SafetyLayer(s, d, 100.0)
    st = RobotState(d.joint_names, home.copy(), np.zeros(len(home)))
    layer.start(st)
    up = home.copy()
    up[d.index("left_shoulder_lift_joint")] -= 0.05
    cmd = RobotCommand(d.joint_names, up)
    layer.apply(cmd, st)
    assert fk(cmd.position)[0, 2] <= p0[0, 2] + 1e-9  # not further out
    down = home.copy()
    down[d.index("left_shoulder_lift_joint")] += 0.005
    cmd = RobotCommand(d.joint_names, down)
    layer.apply(cmd, st)
    assert fk(cmd.position)[0, 2] < p0[0, 2]  # back toward the box is fine


def test_vanishing_headset_holds_the_simulated_arms():
    """End to end: the operator's headset stops sending at 1.2 s; the arms (real IK, MuJoCo) hold.

    On an injected clock (MuJoCo steps one control period per write), so every count is exact."""
    from scene_run import have_plugin

    if not have_plugin(Kind.CONTROL_MODE, "arm-ik"):
        pytest.skip("control mode arm-ik not installed")
    pipe = build_pipeline(load_pipeline("default", overrides=["xr.engage_at_s=0.3"]))
    clock = fakes.FakeClock()
    loop = ControlLoop(pipe, clock=clock, sleep=clock.sleep)
    pipe.xr = fakes.ClockedOperator(pipe.xr.operator, clock, loop.period_ns, stop_s=1.2)
    q, ee, t = [], [], []

    def on_tick(lp):
        q.append(lp.state.position.copy())
        ee.append(lp.p.robot.body_pose("left_ee")[0])
        t.append(lp.frame.predict_time_us / 1e6)

    loop.on_tick = on_tick
    s = loop.run(duration_s=2.0, install_signals=False)
    # tick i sees frame min(i, 108) (1.2 s at 90 Hz), older than 0.1 s from tick 118 on
    assert s["ticks"] == 181 and t[108] == t[-1] == pytest.approx(1.2, abs=1e-6)
    assert s["safety"]["watchdog_holds"] == 1 and s["stale_xr_ticks"] == 181 - 118
    moving = np.ptp(np.array(q[54:99]), axis=0).max()
    assert moving > 0.005  # the arms were following the operator
    held = np.array(ee[-30:])
    assert np.ptp(held, axis=0).max() < 5e-4  # < 0.5 mm drift while holding
