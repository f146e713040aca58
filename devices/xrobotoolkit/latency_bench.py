"""``xrtk bench latency``: hand motion to robot command, the fixed-rate loop beside the loop
synchronised to the headset, in one run.

An emulated headset (:class:`~xrtk.devices.xrobotoolkit.emulator.HeadsetEmulator`, in a process of
its own, as a headset is another machine) connects over loopback TCP to the real ``pico`` source of
the default pipeline (MuJoCo dual UR5e, arm IK with placo) and sends full tracking packets (head,
controllers with the grip held, both hands, body, motion trackers; ~17 kB) at 90 Hz with a
Wi-Fi-like delay (:func:`send_offsets_ns`). For every packet it keeps the monotonic time right after
``sendall`` returned (the last byte is on the socket). In the xrtk process two thin wrappers keep
one clock reading each, per tick, so the loop itself is the shipped one:

* the XR source wrapper: when the server thread published the packet's frame (``on_frame``), and
  when the tick that first got it from ``latest()`` started;
* the robot wrapper: when that tick called ``robot.write()`` with the command computed from it.

Motion-to-command latency = write - send, split into socket -> frame (receive, parse, decode,
publish), frame -> tick start (the wait for a tick: what ``loop.sync`` changes) and tick start ->
write (gate, robot read, arm IK, safety). A packet that never reaches a command is counted: not
decoded (a newer packet came in the same read, latest-value) or never used (a newer frame was
published before a tick took it). Packets are identified by their ``predictTime`` field.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np

from xrtk.argtypes import positive_seconds
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.interfaces import RobotBackend, XRSource
from xrtk.stats import machine_description, percentiles_us
from xrtk.types import RobotCommand, RobotDescription, RobotState, XRFrame

RATE_HZ = 90.0
POOL = 180  # distinct packets (2 s of motion), sent forwards then backwards so the motion is continuous
MARK = b"987654321.0"  # the predictTime of the pool's packets, replaced by each packet's id
ID0 = 1_000_000  # packet i is sent with predictTime ID0 + i (us)
TARGET_P50_US, TARGET_P99_US, TARGET_RATIO = 1500.0, 3000.0, 3.0
CASES = (("fixed", "fixed-rate loop (sync: fixed, baseline)"), ("xr", "synchronised loop (sync: xr)"))
SEGMENTS = (
    ("socket_to_frame", "socket -> frame"),
    ("frame_to_tick", "frame -> tick start"),
    ("tick_to_write", "tick start -> write"),
)


# -- the emulated headset (its own process) -----------------------------------------------------


def send_offsets_ns(n: int, period_ns: float, rng: np.random.Generator) -> np.ndarray:
    """When packet i leaves the headset, in ns after the first: the app's regular frame clock
    (``period_ns``) plus a
    Wi-Fi-like delay: a gamma-distributed queueing delay (mean 0.8 ms, p99 ~2.7 ms) and, for 1 % of
    the packets, a 4-12 ms stall (a retransmission); TCP keeps the order, so the packets behind a
    stalled one leave right after it (head-of-line blocking: a burst)."""
    nominal = np.arange(n) * period_ns
    delay = rng.gamma(2.0, 0.4e6, n)
    stalls = rng.random(n) < 0.01
    delay[stalls] += rng.uniform(4e6, 12e6, int(stalls.sum()))
    return np.maximum.accumulate(nominal + delay).astype(np.int64)


def packet_pool(size: int = POOL) -> list[bytes]:
    """``size`` full tracking payloads along the synthetic operator's path, grips held, each with
    ``predictTime`` = :data:`MARK` (replaced per packet)."""
    import dataclasses

    from xrtk.devices.xrobotoolkit.emulator import full_frame
    from xrtk.devices.xrobotoolkit.encode import tracking_payload

    out = []
    for k in range(size):
        f = full_frame(2.0 + k / RATE_HZ, seed=k % 7)
        assert f.left is not None and f.right is not None
        f.left, f.right = dataclasses.replace(f.left, grip=1.0), dataclasses.replace(f.right, grip=1.0)
        f.predict_time_us = float(MARK)
        payload = tracking_payload(f, exact=False)
        assert payload.count(MARK) == 1
        out.append(payload)
    return out


def headset_period_ns(seconds: float, rate_hz: float = RATE_HZ) -> float:
    """The emulated headset's frame period: 1 / ``rate_hz`` made longer by one period per
    ``seconds``, so the phase between its frames and a fixed-rate loop's ticks (whose clocks would
    drift apart in a real session) sweeps one whole period over the measured window: the fixed
    loop's figures are its average over every phase, not one lucky or unlucky phase."""
    period = 1e9 / rate_hz
    return period * (1.0 + 1.0 / (seconds * rate_hz))


def headset_process(port: int, n: int, period_ns: float, seed: int, out: Any) -> None:
    """Connect to ``port``, send ``n`` packets on the :func:`send_offsets_ns` schedule (a heartbeat
    every 5 s), stop early when the link closes; send back [(packet id, monotonic ns after sendall)]."""
    from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, headset_frame
    from xrtk.devices.xrobotoolkit.framing import CMD_STATE_JSON

    pool = packet_pool()
    order = [*range(len(pool)), *range(len(pool) - 2, 0, -1)]
    offsets = send_offsets_ns(n, period_ns, np.random.default_rng(seed))
    sent: list[tuple[int, int]] = []
    try:
        with HeadsetEmulator("127.0.0.1", port, serial="LATENCY") as hs:
            hs.heartbeat()
            t0 = time.monotonic_ns() + 50_000_000
            next_beat = t0 + 5_000_000_000
            for i in range(n):
                due = t0 + int(offsets[i])
                wait = due - time.monotonic_ns()
                if wait > 0:
                    time.sleep(wait / 1e9)
                data = headset_frame(
                    CMD_STATE_JSON, pool[order[i % len(order)]].replace(MARK, b"%d.0" % (ID0 + i))
                )
                hs.send(data)
                sent.append((ID0 + i, time.monotonic_ns()))
                if due >= next_beat:
                    hs.heartbeat()
                    next_beat += 5_000_000_000
    except OSError:
        pass  # the bench closed the link: the run is over
    out.send(sent)
    out.close()


# -- the probes (thin wrappers; one clock reading per tick) -------------------------------------


class ProbeXR(XRSource):
    """The pipeline's ``pico`` source, noting when each frame was published (server thread) and
    when the tick that first took it started. ``on_connect(port)`` runs once it listens."""

    def __init__(self, inner: Any, on_connect: Any):
        self.inner, self.on_connect = inner, on_connect
        self.live, self.signals_frames = inner.live, inner.signals_frames
        self.published: dict[int, int] = {}
        self.last_call: tuple[int, XRFrame | None] = (0, None)

    def connect(self) -> None:
        self.inner.connect()
        self.inner.server.on_frame = self._published
        self.on_connect(self.inner.port)

    def _published(self, serial: str, frame: XRFrame) -> None:
        self.published.setdefault(round(frame.predict_time_us), time.monotonic_ns())

    def close(self) -> None:
        self.inner.close()

    def latest(self) -> XRFrame | None:
        t = time.monotonic_ns()
        frame = self.inner.latest()
        self.last_call = (t, frame)
        return frame

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        return self.inner.wait_frame(after, timeout_s)

    def health(self) -> dict[str, Any]:
        return self.inner.health()


class ProbeRobot(RobotBackend):
    """The pipeline's robot, noting per frame when the first tick that used it started (its
    ``latest()`` call, read here because ``read()`` comes right after it in a tick) and wrote."""

    def __init__(self, inner: RobotBackend, xr: ProbeXR):
        self.inner, self.xr = inner, xr
        self.started: dict[int, int] = {}
        self.written: dict[int, int] = {}
        self._key: int | None = None

    @property
    def description(self) -> RobotDescription:
        return self.inner.description

    def connect(self) -> None:
        self.inner.connect()

    def close(self) -> None:
        self.inner.close()

    def read(self) -> RobotState:
        t, frame = self.xr.last_call
        self._key = None if frame is None else round(frame.predict_time_us)
        if self._key is not None:
            self.started.setdefault(self._key, t)
        return self.inner.read()

    def write(self, command: RobotCommand) -> None:
        if self._key is not None and self._key not in self.written:
            self.written[self._key] = time.monotonic_ns()
        self.inner.write(command)

    def hold(self) -> None:
        self._key = None
        self.inner.hold()

    def health(self) -> dict[str, Any]:
        return self.inner.health()


# -- one case ---------------------------------------------------------------------------------


def run_case(sync: str, seconds: float, warmup_s: float, seed: int, loop_keys: str = "") -> dict[str, Any]:
    """The default pipeline with the ``pico`` source paced by ``loop.sync: sync`` (``loop_keys``:
    more keys of the ``loop:`` section, ``"max_period_s: 0.02, "``), fed by the emulated headset for
    ``warmup_s + seconds``; the latencies of the packets sent in the last ``seconds`` (ns arrays)
    and the counts."""
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    spec = load_pipeline(
        "default",
        [
            "xr={type: pico, bind: 127.0.0.1, port: 0, discovery: false, rtt_interval_s: 0}",
            f"loop={{{loop_keys}sync: {sync}, start_timeout_s: 120}}",
        ],
    )
    pipe = build_pipeline(spec)
    ctx = mp.get_context("spawn")
    rx, tx = ctx.Pipe(duplex=False)
    n = int((warmup_s + seconds + 30.0) * RATE_HZ)  # more than needed: the link's close ends it
    procs: list[Any] = []

    def start_headset(port: int) -> None:
        period = headset_period_ns(seconds)
        p = ctx.Process(target=headset_process, args=(port, n, period, seed, tx), daemon=True)
        p.start()
        procs.append(p)

    xr = ProbeXR(pipe.xr, start_headset)
    robot = ProbeRobot(pipe.robot, xr)
    pipe.xr, pipe.robot = xr, robot
    loop = ControlLoop(pipe)
    try:
        summary = loop.run(warmup_s + seconds, install_signals=False)
        sent = rx.recv() if rx.poll(60.0) else []
    finally:
        for p in procs:
            p.join(30.0)
            if p.is_alive():
                p.kill()
    lo = loop.started_ns + int(warmup_s * 1e9)
    hi = lo + int(seconds * 1e9)
    window = [(k, t) for k, t in sent if lo <= t < hi]
    total, segs = [], {name: [] for name, _ in SEGMENTS}
    not_decoded = never_used = 0
    for key, t_sent in window:
        t_pub = xr.published.get(key)
        t_start, t_write = robot.started.get(key), robot.written.get(key)
        if t_pub is None:
            not_decoded += 1
            continue
        if t_start is None or t_write is None:
            never_used += 1
            continue
        total.append(t_write - t_sent)
        segs["socket_to_frame"].append(t_pub - t_sent)
        segs["frame_to_tick"].append(t_start - t_pub)
        segs["tick_to_write"].append(t_write - t_start)
    return {
        "sync": loop.sync,
        "sent": len(window),
        "total": np.array(total, dtype=np.int64),
        "segments": {k: np.array(v, dtype=np.int64) for k, v in segs.items()},
        "not_decoded": not_decoded,
        "never_used": never_used,
        "summary": summary,
    }


# -- the benchmark ------------------------------------------------------------------------------


def _stats(ns: np.ndarray) -> dict[str, Any]:
    s = percentiles_us(ns)
    s["max_us"] = round(float(ns.max()) / 1e3, 1) if ns.size else 0.0
    return s


def case_rows(results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per case: one motion-to-command row, then one row per segment (vs_baseline: / the fixed loop)."""
    base = results["fixed"]
    rows = []
    for sync, label in CASES:
        r = results[sync]
        s, b = _stats(r["total"]), _stats(base["total"])
        rows.append(
            {
                "case": f"motion-to-command, {label}",
                "n": s["n"],
                "median_us": s["median_us"],
                "p99_us": s["p99_us"],
                "max_us": s["max_us"],
                "vs_baseline": round(s["median_us"] / b["median_us"], 3) if b["median_us"] else "",
                "not_decoded": r["not_decoded"],
                "never_used": r["never_used"],
                "target": ""
                if sync == "fixed"
                else f"p50 <= {TARGET_P50_US:g}, p99 <= {TARGET_P99_US:g}, >= 3x lower p50",
            }
        )
        for seg, seg_label in SEGMENTS:
            s, b = _stats(r["segments"][seg]), _stats(base["segments"][seg])
            rows.append(
                {
                    "case": f"  {sync}: {seg_label}",
                    "n": s["n"],
                    "median_us": s["median_us"],
                    "p99_us": s["p99_us"],
                    "max_us": s["max_us"],
                    "vs_baseline": round(s["median_us"] / b["median_us"], 3) if b["median_us"] > 0 else "",
                }
            )
    return rows


def target_notes(rows: list[dict[str, Any]]) -> list[str]:
    fixed, synced = rows[0], rows[len(SEGMENTS) + 1]
    ratio = fixed["median_us"] / synced["median_us"] if synced["median_us"] else 0.0

    def verdict(ok: bool) -> str:
        return "met" if ok else "MISSED"

    return [
        f"target sync p50 <= {TARGET_P50_US:g} us: {verdict(0 < synced['median_us'] <= TARGET_P50_US)} ({synced['median_us']} us)",
        f"target sync p99 <= {TARGET_P99_US:g} us: {verdict(0 < synced['p99_us'] <= TARGET_P99_US)} ({synced['p99_us']} us)",
        f"target sync p50 >= {TARGET_RATIO:g}x lower than fixed: {verdict(ratio >= TARGET_RATIO)} ({ratio:.2f}x)",
    ]


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    periods = "".join(
        f"{key}: {value}, "
        for key, value in (("max_period_s", args.max_period_s), ("min_period_s", args.min_period_s))
        if value is not None
    )
    results = {
        sync: run_case(sync, args.seconds, args.warmup, args.seed, periods if sync == "xr" else "")
        for sync, _ in CASES
    }
    rows = case_rows(results)
    notes = target_notes(rows)
    for sync, _ in CASES:
        s = results[sync]["summary"]
        notes.append(
            f"{sync}: {s['ticks']} ticks at {s['achieved_hz']} Hz, {s['overruns']} overruns, tick p50 "
            f"{s['tick']['p50_us']} us; loop {s['loop']}"
        )
    notes.append(
        "latency = robot.write() of the first command computed from a packet - the headset's sendall() "
        "returning (same monotonic clock); packets at 90 Hz with a gamma delay (mean 0.8 ms) and 1 % "
        "4-12 ms stalls; not_decoded = superseded by a newer packet in the same read, never_used = "
        "a newer frame came before a tick took it; the machine's load moves every figure: compare "
        "the rows of one run"
    )
    try:
        load = "load average %.2f %.2f %.2f" % os.getloadavg()  # noqa: UP031
    except OSError:
        load = ""
    return {
        "rows": rows,
        "columns": [
            "case",
            "n",
            "median_us",
            "p99_us",
            "max_us",
            "vs_baseline",
            "not_decoded",
            "never_used",
            "target",
        ],
        "notes": notes,
        "machine": f"{machine_description()}, {load}",
        "loop": {sync: results[sync]["summary"]["loop"] for sync, _ in CASES},
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--seconds", type=positive_seconds, default=30.0, help="measured seconds per case (default 30)"
    )
    p.add_argument(
        "--warmup", type=positive_seconds, default=2.0, help="seconds per case before measuring (default 2)"
    )
    p.add_argument("--seed", type=int, default=1, help="seed of the network delay (default 1)")
    for key in ("max_period_s", "min_period_s"):
        p.add_argument(
            f"--{key.replace('_', '-')}",
            dest=key,
            type=positive_seconds,
            default=None,
            help=f"loop.{key} of the synchronised case (default: the pipeline's default)",
        )


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "latency",
            "motion-to-command latency over loopback TCP: the fixed-rate loop vs the loop synchronised to the headset",
            run_bench,
            add_arguments,
        )
    ]
