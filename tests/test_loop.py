"""The control loop: absolute deadlines, stage timing, the start gate, the watchdog, SIGUSR1, clean stop.

Timing is checked on an injected clock (``fakes.FakeClock``: only the loop's sleeps advance it), so
every count below is exact whatever the machine's load; threads meet on events, never on sleeps.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

import fakes
import numpy as np
import pytest

from xrtk.buttons import Button
from xrtk.errors import DeviceError
from xrtk.interfaces import XRSource
from xrtk.loop import ControlLoop, format_summary, snapshot
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.stats import LatencyHistogram
from xrtk.types import RobotCommand

PIPE = """\
rate_hz: 200
xr: {type: synthetic}
robot: {type: fake-robot, joints: 3}
control:
  - {type: sine, joint: j0}
safety: {ramp_s: 0.0}
"""
PERIOD_NS = 5_000_000  # 200 Hz


def build(fake_registry, extra: str = ""):
    return build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=PIPE + extra))


def clocked(fake_registry, extra: str = "", **script):
    """A pipeline whose XR source is a ScriptXR on a FakeClock, and a loop on that clock."""
    pipe = build(fake_registry, extra)
    clock = fakes.FakeClock()
    pipe.xr = fakes.ScriptXR(clock, **script)
    return pipe, clock


def loop_on(pipe, clock, on_tick=None) -> ControlLoop:
    return ControlLoop(pipe, on_tick, clock=clock, sleep=clock.sleep)


def test_ticks_run_on_absolute_deadlines(fake_registry):
    pipe, clock = clocked(fake_registry)
    starts = []
    s = loop_on(pipe, clock, lambda lp: starts.append(lp.p.xr.frame.recv_ns)).run(0.5, install_signals=False)
    assert s["ticks"] == 100 and s["overruns"] == 0 and s["skipped_ticks"] == 0
    assert np.array_equal(np.diff(starts), np.full(99, PERIOD_NS))  # tick k starts at t0 + k * period
    assert s["duration_s"] == 0.5 and s["stop_reason"] == "duration reached"
    for stage in ("xr_read", "robot_read", "mode:sine", "safety", "robot_write"):
        assert s["stages"][stage]["count"] == s["ticks"]
    assert s["control_modes"]["sine"]["updates"] == s["ticks"]
    assert s["stale_xr_ticks"] == s["waiting_xr_ticks"] == 0
    assert s["loop"] == {"sync": "fixed"}  # auto: the fake headset cannot signal its frames
    assert "control mode sine" in format_summary(s) and "loop: sync fixed" in format_summary(s)


def test_an_overrun_skips_the_missed_deadlines_instead_of_bunching(fake_registry):
    pipe, clock = clocked(fake_registry)
    starts = []

    def on_tick(lp):
        starts.append(lp.p.xr.frame.recv_ns)
        if lp.ticks == 10:
            clock.advance(2.5 * PERIOD_NS / 1e9)  # tick 10 (due at 9 periods) ends at 11.5 periods

    s = loop_on(pipe, clock, on_tick).run(0.1, install_signals=False)
    t = (np.array(starts) - starts[0]) / PERIOD_NS
    assert list(t[8:13]) == [8, 9, 11.5, 12, 13]  # deadline 10 skipped, 11 run late at once, then on time
    assert s["overruns"] == 1 and s["skipped_ticks"] == 1 and s["ticks"] + s["skipped_ticks"] == 20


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
    pipe, clock = clocked(fake_registry)

    def boom(*a):
        raise RuntimeError("solver exploded")

    pipe.modes[0].update = boom  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="solver exploded"):
        loop_on(pipe, clock).run(duration_s=1.0, install_signals=False)
    assert pipe.robot.holds == 1 and not pipe.robot.connected


def test_watchdog_holds_when_the_headset_vanishes(fake_registry):
    # the start gate takes one frame, the first 10 ticks get fresh ones, then the last one ages:
    # at 200 Hz it is older than 0.1 s from tick 30 on
    pipe, clock = clocked(fake_registry, fresh_calls=11)
    s = loop_on(pipe, clock).run(0.3, install_signals=False)
    mode = pipe.modes[0]
    assert s["ticks"] == 60 and s["stale_xr_ticks"] == 30 and mode.none_frames == 30
    assert mode.resets == 1 and s["safety"]["watchdog_holds"] == 1 and s["waiting_xr_ticks"] == 0
    q = np.array(pipe.robot.writes[29:])
    assert np.ptp(q, axis=0).max() == 0.0  # while stale the joint held still


def test_the_first_tick_waits_for_the_xr_sources_first_frame(fake_registry):
    """Fault 8: a source slow to deliver its first frame (a starved synthetic thread) is no tracking loss."""
    go = threading.Event()
    pipe = build(fake_registry, "recorder: {type: fake-recorder}\n")
    pipe.xr = xr = fakes.ScriptXR(go=go, live=False)
    loop = ControlLoop(pipe, on_tick=lambda lp: lp.stop("enough") if lp.ticks == 30 else None)
    result = {}
    runner = threading.Thread(target=lambda: result.update(loop.run(install_signals=False)))
    runner.start()
    assert xr.polled.wait(30)  # the loop asked for a frame three times and got none...
    ticks_before = loop.ticks
    go.set()  # ...now the headset streams
    runner.join(60)
    assert ticks_before == 0
    assert result["ticks"] == 30 and result["stale_xr_ticks"] == 0 and result["waiting_xr_ticks"] == 0
    assert result["safety"]["watchdog_holds"] == 0 and pipe.modes[0].updates == 30
    samples = pipe.recorder.samples
    assert len(samples) == 30 and all(smp.frame is not None for smp in samples)


def test_the_first_tick_waits_for_every_video_source(fake_registry):
    pipe = build(fake_registry, "video: {sources: [{type: fake-video, name: cam}]}\n")
    cam = pipe.video_sources[0]
    loop = ControlLoop(pipe, on_tick=lambda lp: lp.stop("enough") if lp.ticks == 5 else None)
    runner = threading.Thread(target=lambda: loop.run(install_signals=False))
    runner.start()
    assert cam.asked.wait(30)
    ticks_before = loop.ticks
    cam.go.set()
    runner.join(60)
    assert ticks_before == 0 and loop.ticks == 5


def test_a_headset_that_never_comes_holds_the_robot_and_is_waiting_not_lost(fake_registry, caplog):
    pipe, clock = clocked(fake_registry, silent=10**9)
    with caplog.at_level(logging.WARNING, "xrtk.loop"):
        s = loop_on(pipe, clock).run(0.2, install_signals=False)
    assert "no fresh frame from the synthetic XR source within 5 s" in caplog.text
    assert s["waiting_xr_ticks"] == s["ticks"] == 40 and s["stale_xr_ticks"] == 0
    assert s["safety"]["watchdog_holds"] == 0 and not s["xr_frames_seen"]
    assert all(np.array_equal(w, np.zeros(3)) for w in pipe.robot.writes)
    assert "the XR source delivered no frame" in format_summary(s)


def test_a_synthetic_source_without_frames_is_an_error(fake_registry):
    pipe, clock = clocked(fake_registry, "loop: {start_timeout_s: 2}\n", silent=10**9, live=False)
    with pytest.raises(DeviceError, match=r"synthetic XR source delivered no fresh frame within 2 s"):
        loop_on(pipe, clock).run(install_signals=False)
    assert pipe.robot.holds == 1 and not pipe.robot.connected


def test_ticks_before_the_first_frame_are_waiting_and_not_recorded(fake_registry):
    # start_timeout_s 0: no start gate; the headset's first frame comes on the 6th tick
    pipe, clock = clocked(
        fake_registry, "loop: {start_timeout_s: 0}\nrecorder: {type: fake-recorder}\n", silent=5
    )
    s = loop_on(pipe, clock).run(0.1, install_signals=False)
    assert s["waiting_xr_ticks"] == 5 and s["stale_xr_ticks"] == 0 and s["safety"]["watchdog_holds"] == 0
    assert len(pipe.recorder.samples) == s["ticks"] - 5 and pipe.modes[0].resets == 0


def test_sigusr1_releases_the_headset_and_resets_the_modes(fake_registry, caplog):
    pipe, clock = clocked(fake_registry)
    before = signal.getsignal(signal.SIGUSR1)

    def on_tick(lp):
        if lp.ticks in (5, 8):
            os.kill(os.getpid(), signal.SIGUSR1)
            pipe.xr.serial = None if lp.ticks == 8 else pipe.xr.serial  # the second time: nothing to release

    with caplog.at_level(logging.INFO, "xrtk.loop"):
        loop_on(pipe, clock, on_tick).run(0.1)
    assert pipe.xr.released == ["SN-1"] and pipe.modes[0].resets == 1
    assert (
        "released headset SN-1; the next other headset to send tracking drives (the released one after "
        "reconnecting)" in caplog.text
    )
    assert "no headset to release" in caplog.text
    assert signal.getsignal(signal.SIGUSR1) is before


def test_the_recorder_keeps_a_read_only_copy_of_each_command_and_gets_button_events(fake_registry):
    """Fault (issue 16.3): every sample held the loop's one reused command, so a recorder reading it
    later saw the last tick's targets; buttons reach the recorder as the gate's edge events."""
    pipe, clock = clocked(fake_registry, "recorder: {type: fake-recorder}\n")
    script = pipe.xr
    scripted = script.latest

    def latest():  # B is held while frames 5..7 are delivered
        f = scripted()
        if f is not None:
            f.right.secondary = 5 <= f.seq <= 7
        return f

    script.latest = latest  # type: ignore[method-assign]
    loop = loop_on(pipe, clock)
    loop.run(0.1, install_signals=False)
    samples, writes = pipe.recorder.samples, pipe.robot.writes[:-1]  # the last write is the hold on close
    assert len(samples) == len(writes) == 20 and len({id(smp.command) for smp in samples}) == 20
    for smp, sent in zip(samples, writes):
        assert smp.command is not loop.command and np.array_equal(smp.command.position, sent)
        assert not smp.command.position.flags.writeable
    b = Button.parse("right.secondary")
    assert [i for i, smp in enumerate(samples) if smp.pressed] == [4] and samples[4].pressed == {b}
    assert [i for i, smp in enumerate(samples) if smp.released] == [7] and samples[7].released == {b}


def test_snapshot_copies_the_base_velocity_and_the_hold():
    cmd = RobotCommand(("a",), np.array([0.1]), base_velocity=np.array([0.2, 0.0, 0.1]), hold=True)
    snap = snapshot(cmd)
    cmd.position[:] = 9.0
    cmd.base_velocity[:] = 9.0
    assert snap.position[0] == 0.1 and snap.base_velocity[0] == 0.2 and snap.hold
    with pytest.raises(ValueError):
        snap.base_velocity[0] = 1.0
    assert snapshot(RobotCommand.empty(("a",))).base_velocity is None


def test_summary_shows_missing_values_as_na_and_a_headset_that_never_connected(fake_registry):
    pipe, clock = clocked(fake_registry)
    s = loop_on(pipe, clock, lambda lp: lp.stop() if lp.ticks == 3 else None).run(install_signals=False)
    s["control_modes"]["sine"]["position_error_mm_mean"] = None
    s["xr"] = {"ever_connected": False}
    text = format_summary(s)
    assert "position_error_mm_mean: n/a" in text and "None" not in text
    assert "no headset ever connected" in text


class NeverSource(XRSource):
    def latest(self):
        return None


def test_a_third_party_source_is_live_by_default():
    assert NeverSource.live and not fakes.ScriptXR(live=False).live


def test_histogram_percentiles():
    h = LatencyHistogram()
    for v in range(1, 1001):
        h.add(v * 1000)  # 1 us .. 1 ms
    assert abs(h.percentile(50) - 500_000) / 500_000 < 0.03
    assert abs(h.percentile(99) - 990_000) / 990_000 < 0.03
    assert h.summary_us()["max_us"] == 1000.0


def test_summary_shows_each_video_source_achieved_and_target_rate(fake_registry):
    pipe, clock = clocked(fake_registry)
    s = loop_on(pipe, clock, lambda lp: lp.stop() if lp.ticks == 3 else None).run(install_signals=False)
    assert "video:" not in format_summary(s)  # no video source: no line
    s["video"] = {"frames": {"head": 590}, "fps": {"head": 29.5}, "target_fps": {"head": 60.0}, "errors": {}}
    assert "  video: head 29.5 of 60 fps (590 frames)" in format_summary(s)
    s["video"]["fps"]["head"], s["video"]["target_fps"]["head"] = None, None
    assert "  video: head n/a of n/a fps (590 frames)" in format_summary(s)
