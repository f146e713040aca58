"""The control loop: rate, stage timing, watchdog, clean stop (robot holds, reverse close order)."""

from __future__ import annotations

import numpy as np

import fakes
from xrtk.interfaces import XRSource
from xrtk.loop import ControlLoop, format_summary
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.stats import LatencyHistogram

PIPE = """\
rate_hz: 200
xr: {type: synthetic, stop_after_s: %s}
robot: {type: fake-robot, joints: 3}
control:
  - {type: sine, joint: j0}
safety: {ramp_s: 0.0}
"""


def build(fake_registry, stop_after=0.0):
    return build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=PIPE % stop_after))


def test_runs_at_rate_and_reports_stages(fake_registry):
    pipe = build(fake_registry)
    s = ControlLoop(pipe).run(duration_s=0.5)
    assert 80 <= s["ticks"] <= 101  # 0.5 s at 200 Hz; a loaded CI machine may skip some
    assert s["ticks"] + s["skipped_ticks"] in range(95, 102)
    for stage in ("xr_read", "robot_read", "mode:sine", "safety", "robot_write"):
        assert s["stages"][stage]["count"] == s["ticks"]
    assert s["control_modes"]["sine"]["updates"] == s["ticks"]
    assert s["stop_reason"] == "duration reached"
    assert "control mode sine" in format_summary(s)


def test_stop_holds_the_robot_and_closes_in_reverse_order(fake_registry):
    fakes.FakeRobot.events.clear()
    pipe = build(fake_registry)
    order = []
    real_close = pipe.xr.close
    pipe.xr.close = lambda: (order.append("xr.close"), real_close())  # type: ignore[method-assign]
    loop = ControlLoop(pipe, on_tick=lambda lp: lp.stop("test") if lp.ticks == 10 else None)
    s = loop.run()
    assert s["ticks"] == 10 and s["stop_reason"] == "test"
    robot = pipe.robot
    assert robot.holds == 1
    assert np.array_equal(robot.writes[-1], robot.writes[-2])  # the hold repeats the position reached
    assert fakes.FakeRobot.events == ["robot.connect", "robot.hold", "robot.close"]
    assert order == ["xr.close"]


def test_error_in_a_tick_still_leaves_robot_held(fake_registry):
    pipe = build(fake_registry)

    def boom(*a):
        raise RuntimeError("solver exploded")

    pipe.modes[0].update = boom  # type: ignore[method-assign]
    loop = ControlLoop(pipe)
    try:
        loop.run(duration_s=1.0)
    except RuntimeError as exc:
        assert "solver exploded" in str(exc)
    else:
        raise AssertionError("the error must propagate")
    assert pipe.robot.holds == 1 and not pipe.robot.connected


def test_watchdog_holds_when_the_headset_vanishes(fake_registry):
    pipe = build(fake_registry, stop_after=0.1)  # the synthetic headset stops sending after 0.1 s
    s = ControlLoop(pipe).run(duration_s=0.6)
    mode = pipe.modes[0]
    assert s["stale_xr_ticks"] > 50
    assert mode.none_frames == s["stale_xr_ticks"]
    assert mode.resets == 1 and s["safety"]["watchdog_holds"] == 1
    # while stale the joint held still
    q = np.array(pipe.robot.writes[-40:])
    assert np.ptp(q, axis=0).max() == 0.0


class NeverSource(XRSource):
    def latest(self):
        return None


def test_no_xr_data_at_all_means_no_motion(fake_registry):
    pipe = build(fake_registry)
    pipe.xr = NeverSource()
    s = ControlLoop(pipe).run(duration_s=0.2)
    assert s["stale_xr_ticks"] == s["ticks"] > 0
    assert all(np.array_equal(w, np.zeros(3)) for w in pipe.robot.writes)


def test_histogram_percentiles():
    h = LatencyHistogram()
    for v in range(1, 1001):
        h.add(v * 1000)  # 1 us .. 1 ms
    assert abs(h.percentile(50) - 500_000) / 500_000 < 0.03
    assert abs(h.percentile(99) - 990_000) / 990_000 < 0.03
    assert h.summary_us()["max_us"] == 1000.0
