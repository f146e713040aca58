"""The control loop: paced by a fixed rate or by the headset, timed per stage, and always leaving the robot safe.

``loop.sync: fixed``: tick k is due at ``t0 + k * period`` (absolute deadlines, so sleeping jitter
never accumulates). A tick that finishes after the next deadline is an overrun; missed deadlines are
skipped, not bunched. ``loop.sync: xr``: a tick starts when the XR source publishes a fresh frame
(waiting in :meth:`XRSource.wait_frame`), no sooner than the minimum and no later than the maximum
period after the previous one; without frames the ticks keep drift-free deadlines of the maximum
period (docs/latency.md). ``auto`` is xr for a headset source that signals its frames. Per tick: the operator gate turns the XR source's newest frame into one
:class:`~xrtk.operator.TickInput` -> read robot -> each control mode (given the gate's frame, or
None) -> safety (a latched e-stop makes the command a hold) -> write robot -> recorder (a read-only
copy of the command and the gate's button events). On Ctrl-C, SIGTERM, the duration running out or
any error the robot holds its position and every device closes in reverse order of connection.

The first tick runs only once every source streams (:meth:`ControlLoop.await_sources`): each video
source has delivered an image and the XR source a frame the gate finds fresh, so a slow start of
one device is never mistaken for lost tracking. Ticks before the XR source's first frame are
*waiting* (the robot holds), not stale. SIGUSR1 releases the headset that drives the session.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from xrtk.capabilities import Interruptible
from xrtk.errors import DeviceError
from xrtk.interfaces import RecordSample, XRSource
from xrtk.operator import GateSettings, OperatorGate, TickInput
from xrtk.pipeline import Pipeline
from xrtk.safety import SafetyLayer, SafetySettings
from xrtk.stats import LatencyHistogram
from xrtk.types import RobotCommand, RobotState, XRFrame

log = logging.getLogger("xrtk.loop")

#: ``sync: xr``: a tick's control step is the time since the previous tick kept within this range
#: of the nominal period (the safety layer keeps the same range)
DT_RANGE = (0.5, 2.0)

#: the gate's counters that the run summary shows in its ``safety`` section
GATE_SAFETY_KEYS = ("watchdog_holds", "estops", "estop_ticks", "estopped")


def gate_settings(s: SafetySettings) -> GateSettings:
    """The operator gate's settings from the pipeline's ``safety:`` section (where users write them)."""
    return GateSettings(s.enabled, s.max_xr_age_s, s.estop_button, s.rearm_button)


def snapshot(command: RobotCommand) -> RobotCommand:
    """A read-only copy of ``command`` (its arrays frozen) for a consumer that keeps it past the tick."""
    position = command.position.copy()
    position.setflags(write=False)
    base = None
    if command.base_velocity is not None:
        base = np.array(command.base_velocity, dtype=float)
        base.setflags(write=False)
    return RobotCommand(command.joint_names, position, base, command.hold)


def _never() -> bool:
    return False


def resolve_sync(sync: str, xr: XRSource) -> str:
    """``fixed`` or ``xr`` for the ``loop.sync`` setting: ``auto`` synchronises to a live source
    that signals its frames (a headset: pico, quest) and runs at the fixed rate otherwise."""
    if sync != "auto":
        return sync
    return "xr" if xr.live and xr.signals_frames else "fixed"


class ControlLoop:
    """Runs a built :class:`Pipeline` at ``spec.rate_hz`` (or synchronised to its XR source,
    ``spec.loop.sync``) and produces a JSON-able summary.

    ``clock`` (monotonic ns) and ``sleep`` (seconds) are replaceable, for tests; XR frames'
    ``recv_ns`` must come from the same clock (the gate ages frames with it). In ``sync: xr`` the
    loop waits in the source's ``wait_frame`` (a test's source advances its fake clock there).
    ``on_tick(loop)`` runs once after every tick.
    """

    def __init__(
        self,
        pipeline: Pipeline,
        on_tick: Callable[[ControlLoop], None] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.p = pipeline
        self._clock = clock
        self._sleep = sleep
        self.rate_hz = pipeline.spec.rate_hz
        self.period_ns = round(1e9 / self.rate_hz)
        self.sync = resolve_sync(pipeline.spec.loop.sync, pipeline.xr)
        self.min_period_ns, self.max_period_ns = pipeline.spec.loop.periods_ns(self.rate_hz)
        #: ``sync: xr`` ticks started by a fresh frame, by the maximum period, and frames that
        #: waited for the minimum period
        self.sync_counts = {"frame_ticks": 0, "timeout_ticks": 0, "min_period_waits": 0}
        self._rate_due = 0  # sync xr: the rate limit's theoretical next start (see _next_synced)
        #: the control step of the tick in progress (s) given to the modes and the safety layer: with
        #: ``sync: xr`` the time since the previous tick's start (within DT_RANGE of 1 / rate_hz);
        #: None (the nominal 1 / rate_hz) for the fixed-rate loop and the first tick
        self.tick_dt_s: float | None = None
        self.safety = SafetyLayer(pipeline.spec.safety, pipeline.robot.description, self.rate_hz)
        robot = pipeline.robot
        self._interrupted = robot.take_interruption if isinstance(robot, Interruptible) else _never
        self.gate = OperatorGate(gate_settings(pipeline.spec.safety), clock)
        self.stages: dict[str, LatencyHistogram] = {}
        self.tick_hist = LatencyHistogram()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.stop_reason = ""
        self._stop = threading.Event()
        self._release_requested = False
        self._connected: list[Any] = []
        self.on_tick = on_tick
        self.command = RobotCommand.empty(pipeline.robot.description.joint_names)
        self.state: RobotState | None = None
        self.tick_input: TickInput | None = None  # the last tick's gate output
        self.frame: XRFrame | None = None  # the newest XR frame the last tick saw (also while holding)
        self.started_ns = 0
        self.elapsed_s = 0.0

    def stop(self, reason: str = "stopped") -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
        self._stop.set()

    def _hist(self, name: str) -> LatencyHistogram:
        h = self.stages.get(name)
        if h is None:
            h = self.stages[name] = LatencyHistogram()
        return h

    # -- lifecycle -----------------------------------------------------------------------------
    def connect(self) -> None:
        p = self.p
        # the XR source connects last, so its first frames are fresh when the first tick runs; it closes first
        for dev in [p.robot, *p.video_sources, *p.video_sinks, *([p.recorder] if p.recorder else []), p.xr]:
            dev.connect()
            self._connected.append(dev)
        self.state = p.robot.read()
        self.safety.start(self.state)
        for m in p.modes:
            m.start(self.state)
        p.video.start()

    def close(self) -> None:
        p = self.p
        if p.robot in self._connected:
            try:
                p.robot.hold()
            except Exception as exc:  # noqa: BLE001
                log.error("robot hold failed: %s", exc)
        p.video.stop()
        for m in p.modes:
            try:
                m.close()
            except Exception as exc:  # noqa: BLE001
                log.error("closing control mode %s failed: %s", m.name, exc)
        for dev in reversed(self._connected):
            try:
                dev.close()
            except Exception as exc:  # noqa: BLE001
                log.error("closing %s failed: %s", type(dev).__name__, exc)
        self._connected.clear()

    # -- one tick ------------------------------------------------------------------------------
    def tick(self) -> None:
        p = self.p
        pc = time.perf_counter_ns
        t0 = pc()
        ti = self.gate.step(p.xr.latest())
        t1 = pc()
        self._hist("xr_read").add(t1 - t0)
        state = p.robot.read()
        t2 = pc()
        self._hist("robot_read").add(t2 - t1)
        if ti.reset:  # the frame just stopped being usable: motion resumes only on a fresh clutch
            self._reset_modes()
        if self._interrupted():  # the robot held by itself (a remote robot's link): likewise
            self._reset_modes()
            self.safety.start(state)
        cmd = self._run_modes(ti.frame, state, self.tick_dt_s or 1.0 / self.rate_hz)
        if self.gate.estopped:  # latched (also while the tracking is stale): every target holds
            cmd.hold = True
        t3 = pc()
        self.safety.apply(cmd, state, self.tick_dt_s)
        t4 = pc()
        self._hist("safety").add(t4 - t3)
        p.robot.write(cmd)
        t5 = pc()
        self._hist("robot_write").add(t5 - t4)
        if p.recorder is not None and ti.reason != "waiting":  # nothing to record before the operator
            images = p.video.latest()
            p.recorder.add(
                RecordSample(self._clock(), state, snapshot(cmd), ti.newest, images, ti.pressed, ti.released)
            )
            self._hist("recorder").add(pc() - t5)
        self.state, self.frame, self.tick_input = state, ti.newest, ti
        self.tick_hist.add(pc() - t0)
        self.ticks += 1

    def _run_modes(self, frame: XRFrame | None, state: RobotState, dt: float) -> RobotCommand:
        """Every control mode writes its joints into the cleared shared command (each timed)."""
        pc = time.perf_counter_ns
        cmd = self.command
        cmd.clear()
        for m in self.p.modes:
            ta = pc()
            m.update(frame, state, cmd, dt)
            self._hist(f"mode:{m.name}").add(pc() - ta)
        return cmd

    def _reset_modes(self) -> None:
        for m in self.p.modes:
            m.reset()

    # -- starting ------------------------------------------------------------------------------
    def await_sources(self) -> None:
        """Wait (up to ``loop.start_timeout_s``) until every video source delivered an image and then
        the XR source a frame the operator gate finds fresh (no older than ``safety.max_xr_age_s``).

        On timeout: video is reported and the loop starts; an XR source of a person (``live``, a
        headset) is reported and the loop starts with the robot holding until frames arrive; any
        other XR source (synthetic, replay) raises DeviceError. A timeout of 0 does not wait.
        """
        p = self.p
        if p.spec.loop.start_timeout_s <= 0:
            return
        deadline = self._clock() + int(p.spec.loop.start_timeout_s * 1e9)
        checks = (
            ("video", lambda: not self._video_waiting()),
            ("xr", lambda: self.gate.fresh(p.xr.latest())),
        )
        for what, ready in checks:
            while not ready():
                if self._stop.is_set():
                    return
                if self._clock() >= deadline:
                    self._start_timed_out(what)
                    break
                self._sleep(0.002)

    def _video_waiting(self) -> list[str]:
        return [name for name, n in self.p.video.frames.items() if n == 0]

    def _start_timed_out(self, what: str) -> None:
        p = self.p
        timeout = f"{p.spec.loop.start_timeout_s:g} s (loop.start_timeout_s)"
        if what == "video":
            log.warning(
                "video source(s) %s delivered no image within %s; starting anyway",
                ", ".join(self._video_waiting()),
                timeout,
            )
        elif p.xr.live:
            log.warning(
                "no fresh frame from the %s XR source within %s; starting anyway: the robot holds "
                "until a headset streams (xrtk doctor shows the address to enter)",
                p.spec.xr.type,
                timeout,
            )
        else:
            raise DeviceError(f"the {p.spec.xr.type} XR source delivered no fresh frame within {timeout}")

    def request_release(self) -> None:
        """Ask the loop to release the driving headset at the next tick (safe from a signal handler)."""
        self._release_requested = True

    def _release_headset(self) -> None:
        self._release_requested = False
        try:
            serial = self.p.xr.release_headset()
        except Exception as exc:  # noqa: BLE001 - a failed release must not stop the robot
            log.error("releasing the headset failed: %s", exc)
            return
        if serial is None:
            log.info("SIGUSR1: no headset to release")
            return
        self._reset_modes()  # the next operator engages afresh (no clutch carried over)
        self.gate.forget_buttons()  # ... and what they hold at first is no press
        log.info(
            "SIGUSR1: released headset %s; the next other headset to send tracking drives "
            "(the released one after reconnecting)",
            serial,
        )

    # -- the loop ------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, install_signals: bool = True) -> dict[str, Any]:
        """Connect, wait for the sources, run until stopped (or ``duration_s``), close; return the summary."""
        old_handlers = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, lambda s, f: self.stop(signal.Signals(s).name))
            old_handlers[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda s, f: self.request_release())
        error: BaseException | None = None
        try:
            self.connect()
            self.await_sources()
            self._run_ticks(duration_s)
        except BaseException as exc:  # noqa: BLE001 - leave the robot safe whatever happened
            error = exc
            self.stop_reason = f"error: {type(exc).__name__}: {exc}"
        finally:
            self.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        if error is not None:
            raise error
        return self.summary()

    def _run_ticks(self, duration_s: float | None) -> None:
        t0 = self._clock()
        self.started_ns = t0
        end = t0 + int(duration_s * 1e9) if duration_s else None
        pace = self._next_synced if self.sync == "xr" else self._next_fixed
        self._rate_due = t0
        start: int | None = t0
        previous: int | None = None
        while start is not None and not self._stop.is_set():
            if self.sync == "xr" and previous is not None:
                self.tick_dt_s = self._tick_dt(start - previous)
            self.tick()
            previous = start
            if self.on_tick:
                self.on_tick(self)
            if self._release_requested:
                self._release_headset()
            start = pace(start, end)
        self.elapsed_s = (self._clock() - t0) / 1e9
        if not self.stop_reason:
            self.stop_reason = "stopped"

    def _tick_dt(self, elapsed_ns: int) -> float:
        """``sync: xr``: the tick's control step for the modes and the safety layer, the time since
        the previous tick's start kept within :data:`DT_RANGE` of the nominal period."""
        lo, hi = DT_RANGE
        period = 1.0 / self.rate_hz
        return min(max(elapsed_ns / 1e9, lo * period), hi * period)

    def _next_fixed(self, start: int, end: int | None) -> int | None:
        """``sync: fixed``: wait for the deadline after ``start`` (the last tick's); return it, or
        None when the run's duration ends first. A tick that ended past that deadline is an overrun,
        and the deadlines it missed entirely are skipped (counted), not bunched."""
        period = self.period_ns
        deadline = start + period
        now = self._clock()
        if now > deadline:
            self.overruns += 1
            missed = (now - deadline) // period
            self.skipped += int(missed)
            deadline += int(missed) * period
        if end is not None and deadline >= end:
            self._sleep_until(min(deadline, end))
            return self._finish_duration()
        self._sleep_until(deadline)
        return deadline

    def _next_synced(self, start: int, end: int | None) -> int | None:
        """``sync: xr``: wait for the next tick after the one that started at ``start``; return its
        start, or None when the run ends first.

        It starts when a frame newer than the one the last tick saw arrives (the start is then the
        arrival), or else at ``start`` plus the maximum period (the start is that deadline, so
        ticks without frames keep drift-free time). Frame ticks are held to the minimum period on
        average, with one tick of burst (a virtual-scheduling rate limit: tick n may start once
        n - 1 minimum periods have passed since the rate was last idle), so a frame right behind
        another (a network stall releasing two) still gets its tick at once, while a flood of
        frames ticks once per minimum period. A tick that ended past its deadline is an overrun;
        the whole maximum periods it missed are skipped (counted) and the next tick runs at once.
        """
        counts = self.sync_counts
        self._rate_due = max(self._rate_due, start) + self.min_period_ns
        deadline = start + self.max_period_ns
        now = self._clock()
        if now > deadline:
            self.overruns += 1
            missed = (now - deadline) // self.max_period_ns
            self.skipped += int(missed)
            deadline += int(missed) * self.max_period_ns
        until = deadline if end is None else min(deadline, end)
        used = self.frame
        frame = self._wait_frame(used, until)
        if self._stop.is_set():
            return None
        if frame is not None and frame is not used:
            earliest = self._rate_due - self.min_period_ns
            if end is not None and max(earliest, self._clock()) >= end:
                self._sleep_until(end)
                return self._finish_duration()
            if self._clock() < earliest:
                counts["min_period_waits"] += 1
                self._sleep_until(earliest)
            counts["frame_ticks"] += 1
            return self._clock()
        if end is not None and deadline >= end:
            self._sleep_until(end)
            return self._finish_duration()
        counts["timeout_ticks"] += 1
        return deadline

    def _wait_frame(self, used: XRFrame | None, until_ns: int) -> XRFrame | None:
        """The XR source's newest frame once it is not ``used``, or at ``until_ns`` whatever it is
        (waiting in the source, in slices of at most 50 ms so a stop request is seen)."""
        xr = self.p.xr
        while not self._stop.is_set():
            remaining = until_ns - self._clock()
            if remaining <= 0:
                return xr.latest()
            frame = xr.wait_frame(used, min(remaining / 1e9, 0.05))
            if frame is not None and frame is not used:
                return frame
        return None

    def _finish_duration(self) -> int | None:
        """None (no next tick): the run's duration is reached."""
        self.stop_reason = self.stop_reason or "duration reached"
        return None

    def _sleep_until(self, deadline_ns: int) -> None:
        while not self._stop.is_set():
            remaining = deadline_ns - self._clock()
            if remaining <= 0:
                return
            self._sleep(min(remaining / 1e9, 0.05))

    # -- results -------------------------------------------------------------------------------
    def pacing(self) -> dict[str, Any]:
        """How ticks were paced: ``sync`` fixed or xr, and for xr the periods and the counts."""
        if self.sync != "xr":
            return {"sync": "fixed"}
        return {
            "sync": "xr",
            "min_period_ms": round(self.min_period_ns / 1e6, 3),
            "max_period_ms": round(self.max_period_ns / 1e6, 3),
            **self.sync_counts,
        }

    def summary(self) -> dict[str, Any]:
        p = self.p
        elapsed = self.elapsed_s or 1e-9
        gate = self.gate.report()

        def health(dev: Any) -> dict:
            try:
                return dev.health()
            except Exception as exc:  # noqa: BLE001
                return {"error": str(exc)}

        return {
            "pipeline": p.spec.name,
            "file": p.spec.file,
            "stop_reason": self.stop_reason,
            "ticks": self.ticks,
            "duration_s": round(elapsed, 3),
            "rate_hz": self.rate_hz,
            "achieved_hz": round(self.ticks / elapsed, 2),
            "overruns": self.overruns,
            "skipped_ticks": self.skipped,
            "loop": self.pacing(),
            "stale_xr_ticks": gate["stale_ticks"],
            "waiting_xr_ticks": gate["waiting_ticks"],
            "xr_frames_seen": self.gate.seen_frame,
            "tick": self.tick_hist.summary_us(),
            "stages": {k: v.summary_us() for k, v in self.stages.items()},
            "control_modes": {m.name: m.report() for m in p.modes},
            "safety": {**self.safety.report(), **{k: gate[k] for k in GATE_SAFETY_KEYS}},
            "xr": health(p.xr),
            "robot": health(p.robot),
            "video": p.video.health() if p.video_sources else {},
            "video_latency": _sink_latency(p.video_sinks),
            "recorder": health(p.recorder) if p.recorder else None,
        }


def no_operator_note(s: dict[str, Any]) -> str | None:
    """One line when the run never had an operator's input (no headset connected, or no frame at all)."""
    if (s.get("xr") or {}).get("ever_connected") is False:
        return "no headset ever connected: the robot held still (xrtk doctor shows the address to enter)"
    if not s.get("xr_frames_seen", True):
        return "the XR source delivered no frame: the robot held still"
    return None


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable run summary."""
    lines = [
        f"xrtk run: {s['pipeline']} ({s['stop_reason']})",
        (
            f"  ticks {s['ticks']} in {s['duration_s']:.2f} s: {s['achieved_hz']:.1f} Hz of {s['rate_hz']:.0f} Hz "
            f"target, {s['overruns']} overruns, {s['skipped_ticks']} skipped, {s['stale_xr_ticks']} ticks without "
            f"fresh XR data, {s['waiting_xr_ticks']} waiting for the headset"
        ),
        f"  tick time p50 {s['tick']['p50_us']:.0f} us, p99 {s['tick']['p99_us']:.0f} us, max {s['tick']['max_us']:.0f} us",
        _format_pacing(s.get("loop") or {"sync": "fixed"}),
        "  stage                      p50 us     p99 us",
    ]
    for name, h in s["stages"].items():
        lines.append(f"    {name:<24}{h['p50_us']:>8.1f}   {h['p99_us']:>8.1f}")
    for name, rep in s["control_modes"].items():
        lines.append(f"  control mode {name}:")
        lines.extend(_format_report(rep, "    "))
    lines.append("  safety: " + ", ".join(f"{k} {_value(v)}" for k, v in s["safety"].items()))
    lines.extend(_video_lines(s.get("video") or {}))
    lines.extend(_latency_lines(s.get("video_latency") or {}))
    if s.get("recorder"):
        lines.append(
            "  recorder: "
            + ", ".join(f"{k} {_value(v)}" for k, v in s["recorder"].items() if not isinstance(v, dict))
        )
    note = no_operator_note(s)
    if note:
        lines.append(f"  xr: {note}")
    return "\n".join(lines)


def _format_pacing(p: dict[str, Any]) -> str:
    if p["sync"] != "xr":
        return "  loop: sync fixed (tick k at t0 + k / rate_hz)"
    return (
        f"  loop: sync xr (a tick per fresh XR frame, {p['min_period_ms']:g}..{p['max_period_ms']:g} ms apart): "
        f"{p['frame_ticks']} on a frame, {p['timeout_ticks']} on the maximum period, "
        f"{p['min_period_waits']} held to the minimum period"
    )


def _sink_latency(sinks: list[Any]) -> dict[str, dict[str, Any]]:
    """Per sink that measures it (``health()["latency_us"]``: a histogram summary per segment, e.g. the
    ``webxr`` sink's send -> decoded / drawn in the page), those summaries."""
    out = {}
    for sink in sinks:
        try:
            lat = sink.health().get("latency_us")
        except Exception:  # noqa: BLE001 - a sink's health must not spoil the summary
            continue
        if isinstance(lat, dict) and lat:
            out[sink.name] = lat
    return out


def _latency_lines(latency: dict[str, dict[str, Any]]) -> list[str]:
    """One line per sink: p50 / p99 in ms of each measured segment with samples."""
    lines = []
    for sink, segments in latency.items():
        parts = [
            f"{name.replace('_to_', ' -> ').replace('_', ' ')} p50 {h['p50_us'] / 1e3:.1f} ms, "
            f"p99 {h['p99_us'] / 1e3:.1f} ms"
            for name, h in segments.items()
            if isinstance(h, dict) and h.get("count")
        ]
        if parts:
            lines.append(f"  video sink {sink}: " + "; ".join(parts))
    return lines


def _video_lines(video: dict[str, Any]) -> list[str]:
    """One line per video source: the rate it achieved, the rate it was set to, its frames."""
    frames = video.get("frames") or {}
    if not frames:
        return []
    fps, target = video.get("fps") or {}, video.get("target_fps") or {}

    def rate(v: Any) -> str:
        return "n/a" if v is None else f"{v:g}"

    parts = [f"{n} {rate(fps.get(n))} of {rate(target.get(n))} fps ({k} frames)" for n, k in frames.items()]
    return ["  video: " + "; ".join(parts)]


def _value(v: Any) -> Any:
    """A report value as shown: None (no samples) as n/a, floats to 3 decimals."""
    if v is None:
        return "n/a"
    if isinstance(v, np.generic):
        v = v.item()
    return round(v, 3) if isinstance(v, float) else v


def _format_report(rep: dict, indent: str) -> list[str]:
    out = []
    for k, v in rep.items():
        if isinstance(v, dict):
            out.append(f"{indent}{k}:")
            out.extend(_format_report(v, indent + "  "))
        else:
            out.append(f"{indent}{k}: {_value(v)}")
    return out
