"""The loop synchronised to the headset (``loop.sync: xr``) and the sources' ``wait_frame``.

The loop tests run on an injected clock: ``FrameTrain`` publishes frames at scripted times of a
``fakes.FakeClock`` and its ``wait_frame`` advances that clock to the next arrival (or to the end
of the wait), so every tick start below is exact whatever the machine's load. The source tests
(synthetic, pico server, replay) wait on real threads with generous timeouts and assert only
what arrived, never how fast.
"""

from __future__ import annotations

import itertools
import os
import signal
import threading

import fakes
import numpy as np
import pytest

from xrtk.devices.replay import ReplaySettings, ReplaySource
from xrtk.devices.synthetic import SyntheticSettings, SyntheticSource
from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, full_frame
from xrtk.devices.xrobotoolkit.server import HeadsetServer, ServerSettings
from xrtk.devices.xrobotoolkit.source import PicoSource
from xrtk.errors import ConfigError
from xrtk.interfaces import XRSource
from xrtk.loop import ControlLoop, format_summary, resolve_sync
from xrtk.pipeline import LoopSettings, build_pipeline, load_pipeline

MS = 1_000_000
PIPE = """\
rate_hz: 100
xr: {type: synthetic}
robot: {type: fake-robot, joints: 3}
control:
  - {type: sine, joint: j0}
safety: {ramp_s: 0.0}
loop: {sync: xr}
"""  # period 10 ms: by default the minimum period is 5 ms, the maximum 15 ms


class FrameTrain(XRSource):
    """Frames published at ``arrivals`` (ns on ``clock``); ``wait_frame`` advances the clock to the
    next arrival or to the end of the wait, whichever comes first. ``waits`` keeps each timeout asked;
    ``during_wait(source)``, when given, runs at the start of every wait."""

    signals_frames = True

    def __init__(self, clock: fakes.FakeClock, arrivals: list[int], during_wait=None):
        self.clock, self.arrivals, self.during_wait = clock, sorted(arrivals), during_wait
        self.published = 0
        self.frame = None
        self.waits: list[float] = []

    def latest(self):
        while self.published < len(self.arrivals) and self.arrivals[self.published] <= self.clock():
            f = fakes.controller_frame(-0.35 + 0.001 * self.published)
            f.recv_ns, f.seq = self.arrivals[self.published], self.published
            self.frame, self.published = f, self.published + 1
        return self.frame

    def wait_frame(self, after, timeout_s):
        self.waits.append(timeout_s)
        if self.during_wait is not None:
            self.during_wait(self)
        f = self.latest()
        if f is not None and f is not after:
            return f
        limit = self.clock() + round(timeout_s * 1e9)
        nxt = self.arrivals[self.published] if self.published < len(self.arrivals) else limit
        self.clock.ns = max(self.clock.ns, min(limit, nxt))
        return self.latest()


def synced(fake_registry, arrivals_ms, loop: str = "", during_wait=None):
    """A sync: xr loop on a FakeClock fed by a FrameTrain (arrivals in ms after the clock's start),
    ``loop`` more keys of the ``loop:`` section; ``ticks`` collects (tick start ns, seq of the frame
    the modes got or None)."""
    text = PIPE.replace("{sync: xr}", "{sync: xr%s}" % (f", {loop}" if loop else ""))
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=text))
    clock = fakes.FakeClock()
    t0 = clock()
    pipe.xr = FrameTrain(clock, [t0 + round(a * MS) for a in arrivals_ms], during_wait)
    ticks: list[tuple[int, int | None]] = []

    def on_tick(lp):  # the modes take no time on the fake clock: now is the tick's start
        f = lp.tick_input.frame
        ticks.append((clock() - t0, None if f is None else f.seq))

    return ControlLoop(pipe, on_tick, clock=clock, sleep=clock.sleep), pipe, ticks


def test_a_tick_starts_on_each_fresh_frame(fake_registry):
    jitter = [0.0, 1.3, -2.1, 0.4, 2.9, -0.7, 0.0, -2.9, 1.1, 0.2] * 5
    arrivals = [10.0 * i + j for i, j in enumerate(jitter)]
    loop, pipe, ticks = synced(fake_registry, arrivals)
    s = loop.run(0.5, install_signals=False)
    # every frame started one tick at the moment it arrived, and that tick's modes got it
    assert ticks == [(round(a * MS), i) for i, a in enumerate(arrivals)]
    assert s["loop"] == {
        "sync": "xr",
        "min_period_ms": 5.0,
        "max_period_ms": 15.0,
        "frame_ticks": 49,  # the first tick needs no wait
        "timeout_ticks": 0,
        "min_period_waits": 0,
    }
    assert s["overruns"] == s["skipped_ticks"] == s["stale_xr_ticks"] == 0
    assert pipe.modes[0].updates == 50 and len(pipe.robot.writes) == 51  # + the hold on close
    assert "sync xr" in format_summary(s) and "49 on a frame" in format_summary(s)


def test_without_frames_the_robot_is_commanded_every_max_period_on_drift_free_deadlines(fake_registry):
    arrivals = [10.0 * i for i in range(5)]  # the headset vanishes after 40 ms
    loop, pipe, ticks = synced(fake_registry, arrivals)
    s = loop.run(0.3, install_signals=False)
    starts = [t for t, _ in ticks]
    assert starts[:5] == [round(a * MS) for a in arrivals]
    assert starts[5:] == [(40 + 15 * k) * MS for k in range(1, 18)]  # 55, 70, .. 295 ms
    assert s["loop"]["timeout_ticks"] == 17 and s["loop"]["frame_ticks"] == 4
    # the robot got a command on every tick; once the frame was too old the mode held
    assert len(pipe.robot.writes) == len(ticks) + 1
    assert s["stale_xr_ticks"] == sum(seq is None for _, seq in ticks) > 0
    assert s["safety"]["watchdog_holds"] == 1 and pipe.modes[0].resets == 1
    assert s["duration_s"] == 0.3 and s["stop_reason"] == "duration reached"


def test_a_late_frame_within_the_max_period_starts_the_tick_when_it_comes(fake_registry):
    loop, _, ticks = synced(fake_registry, [0.0, 10.0, 24.0, 30.0])  # the third is 4 ms late
    loop.run(0.04, install_signals=False)
    assert [t for t, _ in ticks] == [0, 10 * MS, 24 * MS, 30 * MS]
    assert loop.sync_counts["timeout_ticks"] == 0


def test_a_flood_of_frames_ticks_at_the_minimum_period(fake_registry):
    arrivals = [0.1 * i for i in range(2000)]  # 10 kHz
    loop, _, ticks = synced(fake_registry, arrivals, "min_period_s: 0.004")
    s = loop.run(0.1, install_signals=False)
    # one tick of burst (the second frame ticks at once), then one tick per minimum period
    assert [t for t, _ in ticks] == [0, MS // 10] + [4 * MS * k for k in range(1, 25)]
    assert s["loop"]["min_period_waits"] == 24 and s["loop"]["frame_ticks"] == 25
    assert all(seq == round(t / (0.1 * MS)) for t, seq in ticks)  # each tick took the newest frame


def test_a_frame_right_behind_another_ticks_at_once_and_a_third_waits(fake_registry):
    # a network stall releases the frames of 30.0 and 30.2 ms back to back, then 30.4 comes
    loop, _, ticks = synced(fake_registry, [0.0, 10.0, 20.0, 30.0, 30.2, 30.4, 40.0, 50.0])
    s = loop.run(0.06, install_signals=False)
    assert ticks == [
        (0, 0),
        (10 * MS, 1),
        (20 * MS, 2),
        (30 * MS, 3),
        (30_200_000, 4),  # at once
        (35 * MS, 5),  # held: two ticks in a row used the burst
        (40 * MS, 6),
        (50 * MS, 7),
    ]
    assert s["loop"]["min_period_waits"] == 1 and s["loop"]["timeout_ticks"] == 0


def test_the_modes_and_the_safety_layer_step_by_the_time_since_the_previous_tick(fake_registry):
    # ticks at 0, 10, 18, 30, 30.2 (burst), 45.2 (maximum period); the step is kept in 5..20 ms
    loop, pipe, _ = synced(fake_registry, [0.0, 10.0, 18.0, 30.0, 30.2])
    mode_dt, safety_dt = [], []
    update, apply = pipe.modes[0].update, loop.safety.apply
    pipe.modes[0].update = lambda f, st, cmd, dt: (mode_dt.append(dt), update(f, st, cmd, dt))[1]
    loop.safety.apply = lambda cmd, st, dt=None: (safety_dt.append(dt), apply(cmd, st, dt))[1]
    loop.run(0.05, install_signals=False)
    assert safety_dt == [None, 0.010, 0.008, 0.012, 0.005, 0.015]  # None: the nominal period
    assert mode_dt == pytest.approx([0.010, 0.010, 0.008, 0.012, 0.005, 0.015])


def test_an_overrun_in_sync_mode_skips_whole_max_periods(fake_registry):
    arrivals = [10.0 * i for i in range(20)]
    loop, _, ticks = synced(fake_registry, arrivals)

    def slow(lp):  # the 3rd tick (at 20 ms) takes 40 ms: past its deadline (35 ms) and the next (50 ms)
        if len(ticks) == 3:
            lp._clock.advance(0.040)

    loop.on_tick = lambda lp: (ticks.append((lp._clock() - 1_000_000_000, lp.tick_input.frame.seq)), slow(lp))
    s = loop.run(0.1, install_signals=False)
    # deadline 35 ms is skipped, 50 ms runs late at once (at 60 ms), as in the fixed-rate loop
    assert s["overruns"] == 1 and s["skipped_ticks"] == 1
    assert [t for t, _ in ticks][:5] == [0, 10 * MS, 20 * MS, 60 * MS, 70 * MS]
    assert ticks[3][1] == 6  # ...on the newest frame


def test_stop_and_sigint_end_a_wait_for_frames_promptly(fake_registry):
    # no frame after the first: the loop waits in slices of at most 50 ms, and a stop (or Ctrl-C)
    # arriving during a wait ends the run with no further tick
    def stop_in_third_wait(src):
        if len(src.waits) == 3:
            loop.stop("operator")

    loop, pipe, _ = synced(fake_registry, [0.0], "max_period_s: 0.5", stop_in_third_wait)
    s = loop.run(install_signals=False)
    assert all(w <= 0.05 for w in pipe.xr.waits) and len(pipe.xr.waits) == 3
    assert s["stop_reason"] == "operator" and s["ticks"] == 1 and pipe.robot.holds == 1

    def sigint_in_second_wait(src):
        if len(src.waits) == 2:
            os.kill(os.getpid(), signal.SIGINT)

    loop, pipe, _ = synced(fake_registry, [0.0], "max_period_s: 0.5", sigint_in_second_wait)
    before = signal.getsignal(signal.SIGINT)
    s = loop.run()
    assert s["stop_reason"] == "SIGINT" and s["ticks"] == 1 and pipe.robot.holds == 1
    assert signal.getsignal(signal.SIGINT) is before


def test_auto_synchronises_to_a_headset_that_signals_its_frames(fake_registry):
    pico = PicoSource(ServerSettings(bind="127.0.0.1", port=0, discovery=False))
    assert resolve_sync("auto", pico) == "xr"
    assert resolve_sync("auto", SyntheticSource(SyntheticSettings())) == "fixed"  # not live
    assert resolve_sync("auto", fakes.ScriptXR()) == "fixed"  # live, but cannot signal
    assert resolve_sync("fixed", pico) == "fixed" and resolve_sync("xr", fakes.ScriptXR()) == "xr"
    pipe = build_pipeline(
        load_pipeline("p.yaml", None, fake_registry, text=PIPE.replace("sync: xr", "sync: auto"))
    )
    assert ControlLoop(pipe).sync == "fixed"  # the synthetic operator keeps the fixed rate


def test_loop_settings_periods_and_errors(fake_registry):
    assert LoopSettings().periods_ns(100.0) == (5 * MS, 15 * MS)
    assert LoopSettings(max_period_s=0.004).periods_ns(100.0) == (4 * MS, 4 * MS)  # min follows a short max
    assert LoopSettings(min_period_s=0.02).periods_ns(100.0) == (20 * MS, 20 * MS)  # max follows a long min
    with pytest.raises(
        ConfigError, match=r"p.yaml:7:\d+ loop: min_period_s 0.02 is longer than max_period_s 0.01"
    ):
        load_pipeline(
            "p.yaml",
            None,
            fake_registry,
            text=PIPE.replace("{sync: xr}", "{min_period_s: 0.02, max_period_s: 0.01}"),
        )
    with pytest.raises(
        ConfigError, match=r"loop.sync: 'headset' is not allowed; choose one of: auto, fixed, xr"
    ):
        load_pipeline("p.yaml", None, fake_registry, text=PIPE.replace("sync: xr", "sync: headset"))


# -- the sources' wait_frame (real threads; waits are bounded, nothing is timed) ----------------


def test_the_synchronised_loop_on_the_real_synthetic_source_ticks_on_newer_frames(fake_registry):
    text = PIPE.replace(
        "xr: {type: synthetic}", "xr: {type: synthetic, hands: false, body: false, trackers: false}"
    )
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=text))
    seen: list[tuple[int, int]] = []  # (frame ticks so far, seq of the frame the tick used)

    def on_tick(lp):
        seen.append((lp.sync_counts["frame_ticks"], lp.tick_input.newest.seq))
        if len(seen) == 20:
            lp.stop("enough")

    s = ControlLoop(pipe, on_tick).run(install_signals=False)
    assert s["loop"]["sync"] == "xr" and s["ticks"] == 20
    assert s["loop"]["frame_ticks"] + s["loop"]["timeout_ticks"] == 19 and s["loop"]["frame_ticks"] > 0
    for (n0, seq0), (n1, seq1) in itertools.pairwise(seen):
        assert seq1 > seq0 if n1 > n0 else seq1 >= seq0  # a tick on a frame got a newer one


class Silent(XRSource):
    def latest(self):
        return None


def test_the_default_wait_frame_sleeps_out_its_timeout_and_returns_the_newest():
    assert Silent().wait_frame(None, 0.001) is None and not Silent.signals_frames


def test_the_synthetic_source_wakes_a_waiter_with_each_new_frame():
    src = SyntheticSource(SyntheticSettings(rate_hz=200.0, hands=False, body=False, trackers=False))
    src.connect()
    try:
        first = src.wait_frame(None, 30.0)
        second = src.wait_frame(first, 30.0)
        assert first is not None and second is not None and second.seq > first.seq
    finally:
        src.close()


def test_the_headset_server_wakes_a_waiter_when_a_tracking_frame_arrives():
    srv = HeadsetServer(ServerSettings(bind="127.0.0.1", port=0, discovery=False, rtt_interval_s=0.0))
    srv.start()
    got: list = []
    try:
        with HeadsetEmulator("127.0.0.1", srv.port, serial="SYNC") as hs:
            waiter = threading.Thread(target=lambda: got.append(srv.wait_frame(None, 30.0)))
            waiter.start()
            hs.send_tracking(full_frame(1.5))
            waiter.join(60)
            assert not waiter.is_alive()
            later = threading.Thread(target=lambda: got.append(srv.wait_frame(got[0], 30.0)))
            later.start()
            hs.send_tracking(full_frame(1.6))
            later.join(60)
    finally:
        srv.stop()
    assert [round(f.predict_time_us) for f in got] == [1_500_000, 1_600_000]


def test_replay_wait_frame_waits_for_the_next_due_frame_and_speed_0_steps_once():
    src = ReplaySource(ReplaySettings(speed=1.0))
    src.connect()
    first = src.wait_frame(None, 30.0)
    second = src.wait_frame(first, 30.0)
    assert first is not None and second is not None and second is not first
    src.close()
    src = ReplaySource(ReplaySettings(speed=0.0))
    src.connect()
    a = src.wait_frame(None, 1.0)
    assert src.latest() is a  # the tick after the wait uses the frame the wait took
    b = src.latest()
    assert b is not a and np.all(np.isfinite(b.right.pose.position))
    src.close()


# -- xrtk bench latency, briefly (it works and reports both cases; nothing is timed) ------------


def test_bench_latency_runs_both_cases_and_writes_its_rows(tmp_path, capsys):
    import json

    from xrtk.cli import main

    out = tmp_path / "latency.json"
    assert main(["bench", "latency", "--seconds", "1", "--warmup", "0.5", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    rows = {r["case"]: r for r in result["rows"]}
    fixed = rows["motion-to-command, fixed-rate loop (sync: fixed, baseline)"]
    synced = rows["motion-to-command, synchronised loop (sync: xr)"]
    assert result["loop"]["fixed"]["sync"] == "fixed" and result["loop"]["xr"]["sync"] == "xr"
    assert result["loop"]["xr"]["frame_ticks"] > 0  # the synchronised case really ticked on frames
    for row in (fixed, synced):
        # about 90 packets were sent in the measured second; most reached a command
        assert 45 <= row["n"] + row["not_decoded"] + row["never_used"] <= 135 and row["n"] >= 30
        assert 0 < row["median_us"] <= row["p99_us"] <= row["max_us"]
    assert fixed["vs_baseline"] == 1.0 and synced["vs_baseline"] > 0
    for sync in ("fixed", "xr"):
        parts = [
            rows[f"  {sync}: {seg}"]
            for seg in ("socket -> frame", "frame -> tick start", "tick start -> write")
        ]
        assert all(p["n"] == rows[f"  {sync}: socket -> frame"]["n"] for p in parts)
    text = capsys.readouterr().out
    assert text.count("target sync") == 3 and ("met" in text or "MISSED" in text)
