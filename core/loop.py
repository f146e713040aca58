"""The control loop: fixed rate, drift-free, timed per stage, and always leaving the robot safe.

Tick k is due at ``t0 + k * period`` (absolute deadlines, so sleeping jitter never accumulates).
A tick that finishes after the next deadline is an overrun; missed deadlines are skipped, not
bunched. Per tick: read XR -> read robot -> each control mode -> safety -> write robot -> recorder.
On Ctrl-C, SIGTERM, the duration running out or any error the robot holds its position and every
device closes in reverse order of connection.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from typing import Any, Callable

import numpy as np

from xrtk.interfaces import RecordSample
from xrtk.pipeline import Pipeline
from xrtk.safety import SafetyLayer
from xrtk.stats import LatencyHistogram
from xrtk.types import RobotCommand

log = logging.getLogger("xrtk.loop")


class ControlLoop:
    """Runs a built :class:`Pipeline` at ``spec.rate_hz`` and produces a JSON-able summary."""

    def __init__(self, pipeline: Pipeline, on_tick: Callable[[ControlLoop], None] | None = None):
        self.p = pipeline
        self.rate_hz = pipeline.spec.rate_hz
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.safety = SafetyLayer(pipeline.spec.safety, pipeline.robot.description, self.rate_hz)
        self.stages: dict[str, LatencyHistogram] = {}
        self.tick_hist = LatencyHistogram()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.stale_ticks = 0
        self.stop_reason = ""
        self._stop = threading.Event()
        self._connected: list[Any] = []
        self.on_tick = on_tick
        self.command = RobotCommand.empty(pipeline.robot.description.joint_names)
        self.state = None
        self.frame = None
        self._was_stale = True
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
        if p.recorder is not None and hasattr(p.recorder, "bind"):
            p.recorder.bind(self)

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
        frame = p.xr.latest()
        age = (time.monotonic_ns() - frame.recv_ns) / 1e9 if frame is not None else float("inf")
        stale = self.safety.xr_stale(age, frame)  # watchdog or latched e-stop; the safety layer counts both
        t1 = pc()
        self._hist("xr_read").add(t1 - t0)
        state = p.robot.read()
        t2 = pc()
        self._hist("robot_read").add(t2 - t1)
        if stale:
            self.stale_ticks += int(self.safety.age_stale)
            if not self._was_stale:
                for m in p.modes:
                    m.reset()
            frame_for_modes = None
        else:
            frame_for_modes = frame
        self._was_stale = stale
        cmd = self.command
        cmd.clear()
        for m in p.modes:
            ta = pc()
            m.update(frame_for_modes, state, cmd, 1.0 / self.rate_hz)
            self._hist(f"mode:{m.name}").add(pc() - ta)
        t3 = pc()
        self.safety.apply(cmd, state)
        t4 = pc()
        self._hist("safety").add(t4 - t3)
        p.robot.write(cmd)
        t5 = pc()
        self._hist("robot_write").add(t5 - t4)
        if p.recorder is not None:
            p.recorder.add(RecordSample(time.monotonic_ns(), state, cmd, frame, p.video.latest()))
            self._hist("recorder").add(pc() - t5)
        self.state, self.frame = state, frame
        self.tick_hist.add(pc() - t0)
        self.ticks += 1

    # -- the loop ------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, install_signals: bool = True) -> dict[str, Any]:
        """Connect, run until stopped (or ``duration_s``), close; return the summary."""
        old_handlers = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, lambda s, f: self.stop(signal.Signals(s).name))
        error: BaseException | None = None
        try:
            self.connect()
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
        period = self.period_ns
        t0 = time.monotonic_ns()
        self.started_ns = t0
        end = t0 + int(duration_s * 1e9) if duration_s else None
        k = 0
        while not self._stop.is_set():
            self.tick()
            if self.on_tick:
                self.on_tick(self)
            k += 1
            now = time.monotonic_ns()
            deadline = t0 + k * period
            if now > deadline:
                self.overruns += 1
                missed = (now - deadline) // period
                if missed:
                    self.skipped += int(missed)
                    k += int(missed)
                    deadline = t0 + k * period
            if end is not None and deadline >= end:
                self.stop_reason = self.stop_reason or "duration reached"
                self._sleep_until(min(deadline, end))
                break
            self._sleep_until(deadline)
        self.elapsed_s = (time.monotonic_ns() - t0) / 1e9
        if not self.stop_reason:
            self.stop_reason = "stopped"

    def _sleep_until(self, deadline_ns: int) -> None:
        while not self._stop.is_set():
            remaining = deadline_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            time.sleep(min(remaining / 1e9, 0.05))

    # -- results -------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        p = self.p
        elapsed = self.elapsed_s or 1e-9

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
            "stale_xr_ticks": self.stale_ticks,
            "tick": self.tick_hist.summary_us(),
            "stages": {k: v.summary_us() for k, v in self.stages.items()},
            "control_modes": {m.name: m.report() for m in p.modes},
            "safety": self.safety.report(),
            "xr": health(p.xr),
            "robot": health(p.robot),
            "video": p.video.health() if p.video_sources else {},
            "recorder": health(p.recorder) if p.recorder else None,
        }


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable run summary."""
    lines = [
        f"xrtk run: {s['pipeline']} ({s['stop_reason']})",
        f"  ticks {s['ticks']} in {s['duration_s']:.2f} s: {s['achieved_hz']:.1f} Hz of {s['rate_hz']:.0f} Hz target, "
        f"{s['overruns']} overruns, {s['skipped_ticks']} skipped, {s['stale_xr_ticks']} ticks without fresh XR data",
        f"  tick time p50 {s['tick']['p50_us']:.0f} us, p99 {s['tick']['p99_us']:.0f} us, max {s['tick']['max_us']:.0f} us",
        "  stage                      p50 us     p99 us",
    ]
    for name, h in s["stages"].items():
        lines.append(f"    {name:<24}{h['p50_us']:>8.1f}   {h['p99_us']:>8.1f}")
    for name, rep in s["control_modes"].items():
        lines.append(f"  control mode {name}:")
        lines.extend(_format_report(rep, "    "))
    lines.append("  safety: " + ", ".join(f"{k} {v}" for k, v in s["safety"].items()))
    if s.get("recorder"):
        lines.append("  recorder: " + ", ".join(f"{k} {v}" for k, v in s["recorder"].items() if not isinstance(v, dict)))
    return "\n".join(lines)


def _format_report(rep: dict, indent: str) -> list[str]:
    out = []
    for k, v in rep.items():
        if isinstance(v, dict):
            out.append(f"{indent}{k}:")
            out.extend(_format_report(v, indent + "  "))
        else:
            if isinstance(v, float):
                v = round(v, 3)
            if isinstance(v, np.generic):
                v = v.item()
            out.append(f"{indent}{k}: {v}")
    return out
