"""``xrtk bench remote``: what the Zenoh link costs, each case beside its one-process baseline.

All on loopback (tcp/127.0.0.1, multicast scouting off), in one run:

* **round trip**: operator write -> the served robot applies it -> its state back (``xrtk serve``'s
  :class:`~xrtk.plugins.remote.serve.RobotServer` in a child process, driven by the ``remote`` robot
  backend, one command per control period as an operator's loop sends them), against the same robot
  backend written and read in this process. Target: the link adds at most 2 ms at p99.
* **XR fan-out**: the publisher's cost per frame (encode + put, on its thread) with 1, 2 and 4
  subscribers, each a child process with a ``remote`` XR source. Target: 4 subscribers cost the
  publisher at most 2x one subscriber.
* **video forward**: capture -> the headset's receiver, a synthetic camera encoded once by the
  ``remote`` video sink and forwarded by the headset sink after the link, against the headset sink
  encoding the same camera itself (the extra latency is the link plus the forwarding).

Children are started with ``spawn`` (a fresh interpreter each); the machine's load shows in the
figures, so compare rows of one run.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.argtypes import at_least
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.stats import machine_description

ROUND_TRIP_TARGET_US = 2000.0  # added p99
FANOUT_TARGET_RATIO = 2.0  # 4 subscribers vs 1, publisher cost
LOOPBACK = "tcp/127.0.0.1:0"


def _stats_us(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, dtype=float) / 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def _row(case: str, samples_ns: list[int], base: float | None, **more: Any) -> dict[str, Any]:
    med, p99 = _stats_us(samples_ns)
    return {
        "case": case,
        "median_us": round(med, 1),
        "p99_us": round(p99, 1),
        "vs_baseline": round(med / base, 2) if base else 1.0,
        "n": len(samples_ns),
        **more,
    }


def _met(ok: bool) -> str:
    return "met" if ok else "MISSED"


# --- XR fan-out ----------------------------------------------------------------------------------
def _xr_subscriber(endpoint: str, conn: Any) -> None:
    """A child: one session connected to ``endpoint``; subscribes/unsubscribes a remote XR source on
    the parent's orders and reports what it received."""
    from xrtk.interfaces import BuildContext
    from xrtk.plugins.remote.session import ZenohSettings, close_session, open_session
    from xrtk.plugins.remote.xr import RemoteXRSettings, RemoteXRSource

    session = open_session(ZenohSettings(connect=[endpoint]))
    src: RemoteXRSource | None = None
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "subscribe":
                src = RemoteXRSource(RemoteXRSettings(key="bench"), BuildContext())
                src.attach(session)
                conn.send(src.probe.wait_synced(arg, 10.0) if src.probe else False)
            elif cmd == "first" and src is not None:
                conn.send(src.wait_frame(None, arg) is not None)
            elif cmd == "count" and src is not None:
                conn.send(src.accepted)
            elif cmd == "stats" and src is not None:
                conn.send(src.health())
                src.close()
                src = None
            elif cmd == "quit":
                return
    finally:
        if src is not None:
            src.close()
        close_session(session)


def bench_fanout(frames: int, rate_hz: float, counts: tuple[int, ...] = (1, 2, 4)) -> tuple[list, list]:
    from xrtk.devices.xrobotoolkit.emulator import full_frame
    from xrtk.plugins.remote.session import ZenohSettings, close_session, listening_endpoints, open_session
    from xrtk.plugins.remote.xr import XRPublisher, xr_key

    ctx = multiprocessing.get_context("spawn")
    session = open_session(ZenohSettings(listen=[LOOPBACK]))
    endpoint = listening_endpoints(session)[0]
    pub = XRPublisher(session, xr_key(ZenohSettings(), "bench"))
    pipes, procs = [], []
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    try:
        for _ in range(max(counts)):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_xr_subscriber, args=(endpoint, child), daemon=True)
            p.start()
            pipes.append(parent)
            procs.append(p)
        template = full_frame(0.5)  # one pose: frames faster than real time must not trip the speed check
        seq = 0

        def next_frame():
            nonlocal seq
            seq += 1
            template.seq, template.recv_ns = seq, time.monotonic_ns()
            return template

        medians: dict[int, float] = {}
        for n in counts:
            active = pipes[:n]
            for c in active:
                c.send(("subscribe", pub.sender))
            if not all(c.recv() for c in active):
                raise RuntimeError("a subscriber's clock probe was never answered")
            for c in active:
                c.send(("first", 0.02))
            waiting = set(range(n))
            deadline = time.monotonic() + 20.0
            while waiting and time.monotonic() < deadline:  # warm-up: until every subscriber has a frame
                pub.publish(next_frame())
                for i in list(waiting):
                    if active[i].poll(0.005):
                        if active[i].recv():
                            waiting.discard(i)
                        else:
                            active[i].send(("first", 0.02))
            if waiting:
                raise RuntimeError(f"{len(waiting)} subscriber(s) received no frame")
            for c in active:
                c.send(("count", None))
            before = [c.recv() for c in active]
            costs = []
            period = 1.0 / rate_hz
            t_next = time.perf_counter()
            for _ in range(frames):
                f = next_frame()
                t0 = time.perf_counter_ns()
                pub.publish(f)
                costs.append(time.perf_counter_ns() - t0)
                t_next += period
                pause = t_next - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
            for c in active:
                c.send(("stats", None))
            got = [c.recv() for c in active]
            received = min(h["accepted"] - b for h, b in zip(got, before))  # of the measured frames
            transit = [h["transit_us"]["p50_us"] for h in got]
            medians[n] = statistics.median(costs) / 1e3
            rows.append(
                _row(
                    f"xr fan-out: publisher per frame, {n} subscriber{'s' if n > 1 else ''}",
                    costs,
                    medians[counts[0]] if n != counts[0] else None,
                    received=f"{received}/{frames}",
                    transit_p50_us=round(statistics.median(transit), 1),
                )
            )
        ratio = medians[counts[-1]] / medians[counts[0]]
        notes.append(
            f"target: XR fan-out to {counts[-1]} subscribers costs the publisher <= {FANOUT_TARGET_RATIO:g}x "
            f"one subscriber: {ratio:.2f}x ({_met(ratio <= FANOUT_TARGET_RATIO)})"
        )
    finally:
        for c in pipes:
            try:
                c.send(("quit", None))
            except (OSError, BrokenPipeError):
                pass
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
        pub.close()
        close_session(session)
    return rows, notes


# --- video forward -------------------------------------------------------------------------------
def _video_latencies(remote: bool, seconds: float, width: int, height: int, fps: float) -> list[int]:
    """capture -> the receiver got the access unit (ns, each frame) for the local or the remote path."""
    from xrtk.devices.video.headset import HeadsetSink, HeadsetSinkSettings
    from xrtk.devices.video.loopback import StreamReceiver
    from xrtk.devices.video.sources import SyntheticVideoSettings, SyntheticVideoSource
    from xrtk.interfaces import BuildContext
    from xrtk.plugins.remote.session import ZenohSettings, close_session, listening_endpoints, open_session
    from xrtk.plugins.remote.video import (
        RemoteVideoSink,
        RemoteVideoSinkSettings,
        RemoteVideoSource,
        RemoteVideoSourceSettings,
    )
    from xrtk.video import VideoHub

    camera = SyntheticVideoSource(SyntheticVideoSettings(width=width, height=height, fps=fps, layout="sbs"))
    robot_hub, operator_hub = VideoHub(), VideoHub()
    robot_hub.add_source("cam", camera)
    sessions: list[Any] = []
    devices: list[Any] = [camera]
    if remote:
        robot = open_session(ZenohSettings(listen=[LOOPBACK]))
        operator = open_session(ZenohSettings(connect=[listening_endpoints(robot)[0]]))
        sessions += [operator, robot]
        sink = RemoteVideoSink(RemoteVideoSinkSettings(key="bench", bitrate=4_000_000, idr_interval=60))
        sink.attach(robot)
        robot_hub.add_sink(sink)
        src = RemoteVideoSource(RemoteVideoSourceSettings(key="bench", camera="cam"), BuildContext())
        src.attach(operator)
        operator_hub.add_source("cam", src)
        devices += [sink, src]
        hub = operator_hub
    else:
        hub = robot_hub
    headset = HeadsetSink(
        HeadsetSinkSettings(bind="127.0.0.1", port=0, cameras={"ZED": "cam"}, bitrate=4_000_000),
        BuildContext(video=hub),
    )
    hub.add_sink(headset)
    devices.append(headset)
    first = threading.Event()
    receiver = StreamReceiver(read_codes=True, on_frame=lambda frame, received_ns: first.set())
    try:
        camera.connect()
        headset.connect()
        robot_hub.start()
        if remote:
            operator_hub.start()
        receiver.request("127.0.0.1", headset.port, width=width, height=height, fps=round(fps), camera="ZED")
        if not first.wait(30.0):
            return []
        start = time.monotonic_ns()
        time.sleep(seconds)  # a benchmark streams for its duration, from the first picture on
        records = [r for r in receiver.snapshot() if r.received_ns >= start]
    finally:
        receiver.close()
        operator_hub.stop()
        robot_hub.stop()
        for d in reversed(devices):
            d.close()
        for s in sessions:
            close_session(s)
    return [r.header_ns - r.capture_ns for r in records]


def bench_video(seconds: float, width: int, height: int, fps: float, rounds: int = 2) -> tuple[list, list]:
    local: list[int] = []
    remote: list[int] = []
    for _ in range(rounds):  # alternating, so a change of the machine's load hits both paths
        local += _video_latencies(False, seconds / rounds, width, height, fps)
        remote += _video_latencies(True, seconds / rounds, width, height, fps)
    if not local or not remote:
        return [], [f"video forward: no frames arrived (local {len(local)}, remote {len(remote)})"]
    base = _stats_us(local)
    rows = [
        _row(f"video {width}x{height}@{fps:g}: local encode -> headset", local, None),
        _row(f"video {width}x{height}@{fps:g}: encoded near camera, Zenoh, forwarded", remote, base[0]),
    ]
    rem = _stats_us(remote)
    notes = [
        (
            f"video forward added latency: median {rem[0] - base[0]:+.0f} us, p99 {rem[1] - base[1]:+.0f} us "
            "(capture -> the access unit at the headset; both paths encode once)"
        )
    ]
    return rows, notes


# --- round trip ----------------------------------------------------------------------------------
ROBOT_TEXT = """name: bench-remote
rate_hz: {rate}
robot: {{type: kinematic, scene: dual_ur5e}}
zenoh: {{listen: [{listen}]}}
serve: {{key: bench, hold_after_s: 1.0}}
"""


def _serve_child(path: str, conn: Any) -> None:
    """A child: ``xrtk serve`` on the pipeline at ``path``; sends its endpoints, serves until told."""
    from xrtk.plugins.remote.serve import RobotServer, load_serve_pipeline
    from xrtk.registry import default_registry

    pipe = load_serve_pipeline(path, [], default_registry())
    server = RobotServer(pipe, on_ready=lambda s: conn.send(list(s.endpoints)))
    threading.Thread(target=lambda: (conn.recv(), server.stop("bench done")), daemon=True).start()
    server.run(None, install_signals=False)


def _echo_child(endpoint: str, conn: Any) -> None:
    """A child: puts every payload it gets on ``bench/ping`` back on ``bench/pong`` (the link alone)."""
    import zenoh

    from xrtk.plugins.remote.session import ZenohSettings, close_session, open_session

    session = open_session(ZenohSettings(connect=[endpoint]))
    pong = session.declare_publisher("xrtk/bench/pong", express=True, priority=zenoh.Priority.REAL_TIME)
    sub = session.declare_subscriber("xrtk/bench/ping", lambda s: pong.put(s.payload))
    conn.send("ready")
    conn.recv()
    sub.undeclare()
    close_session(session)


def bench_echo(count: int, rate_hz: float) -> list[int]:
    """Round trips of a command-sized payload through a child that echoes it, ``rate_hz`` of them a
    second: Zenoh alone (ns)."""
    import zenoh

    from xrtk.plugins.remote.session import ZenohSettings, close_session, listening_endpoints, open_session

    session = open_session(ZenohSettings(listen=[LOOPBACK]))
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_echo_child, args=(listening_endpoints(session)[0], child), daemon=True)
    proc.start()
    got = threading.Condition()
    last = [-1]

    def on_pong(sample: Any) -> None:
        with got:
            last[0] = int.from_bytes(sample.payload.to_bytes()[:8], "little")
            got.notify_all()

    sub = session.declare_subscriber("xrtk/bench/pong", on_pong)
    ping = session.declare_publisher("xrtk/bench/ping", express=True, priority=zenoh.Priority.REAL_TIME)
    out: list[int] = []
    try:
        if not parent.poll(60.0):
            raise RuntimeError("the echo child did not come up within 60 s")
        parent.recv()
        pad = bytes(200)  # about a 14-joint command message
        due = time.perf_counter()
        for i in range(count + 50):
            due += 1.0 / rate_hz
            pause = due - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            t0 = time.perf_counter_ns()
            ping.put(i.to_bytes(8, "little") + pad)
            with got:
                ok = got.wait_for(lambda i=i: last[0] >= i, 1.0)
            if ok and i >= 50:  # the first ones: until the echo's subscriber matched, and warm-up
                out.append(time.perf_counter_ns() - t0)
    finally:
        parent.send("stop")
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.terminate()
        sub.undeclare()
        ping.undeclare()
        close_session(session)
    return out


def _commands(desc: Any, n: int) -> list[np.ndarray]:
    """``n`` joint targets moving slowly about home (within every limit)."""
    home = desc.home_position()
    return [home + 0.002 * np.sin(i / 10.0) for i in range(n)]


def bench_round_trip(count: int, rate_hz: float) -> tuple[list, list]:
    from xrtk.interfaces import BuildContext
    from xrtk.pipeline import build_pipeline, load_pipeline
    from xrtk.plugins.remote.robot import RemoteRobot, RemoteRobotSettings
    from xrtk.plugins.remote.session import zenoh_settings
    from xrtk.types import RobotCommand

    tmp = Path(tempfile.mkdtemp(prefix="xrtk-bench-remote-"))
    robot_file = tmp / "robot.yaml"
    robot_file.write_text(ROBOT_TEXT.format(rate=rate_hz, listen=LOOPBACK), encoding="utf-8")
    # baseline: the same robot backend, written and read in this process
    spec = load_pipeline(str(robot_file), ["xr={type: none}"])  # serve fills in the same
    local = build_pipeline(spec).robot
    local.connect()
    base = []
    try:
        for q in _commands(local.description, count):
            cmd = RobotCommand(local.description.joint_names, q)
            t0 = time.perf_counter_ns()
            local.write(cmd)
            local.read()
            base.append(time.perf_counter_ns() - t0)
    finally:
        local.close()
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve_child, args=(str(robot_file), child), daemon=True)
    proc.start()
    robot = None
    try:
        if not parent.poll(60.0):
            raise RuntimeError("xrtk serve did not come up within 60 s")
        endpoints = parent.recv()
        text = (
            f"rate_hz: {rate_hz}\nxr: {{type: synthetic}}\nrobot: {{type: remote, key: bench}}\n"
            f"zenoh: {{connect: [{endpoints[0]}]}}\n"
        )
        op_spec = load_pipeline("operator.yaml", text=text)
        ctx_op = BuildContext(spec=op_spec, rate_hz=rate_hz)
        robot = RemoteRobot(RemoteRobotSettings(key="bench"), ctx_op)
        applied = _AppliedWatch(zenoh_settings(op_spec), robot.sender)
        robot.connect()
        rtt = []
        period = 1.0 / rate_hz  # one command per control tick, as an operator's loop sends them
        due = time.perf_counter()  # (the served robot applies at most one per period on average)
        for i, q in enumerate(_commands(robot.description, count + 20)):
            due += period
            pause = due - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            cmd = RobotCommand(robot.description.joint_names, q)
            t0 = time.perf_counter_ns()
            robot.write(cmd)
            if not applied.wait(robot.counts["commands_sent"], 1.0):
                continue  # lost (counted below)
            if i >= 20:  # warm-up
                rtt.append(time.perf_counter_ns() - t0)
        applied.close()
    finally:
        if robot is not None:
            robot.close()
        parent.send("stop")
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.terminate()
    if not rtt:
        return [], ["round trip: no command came back applied"]
    b = _stats_us(base)
    r = _stats_us(rtt)
    added_p99 = r[1] - b[1]
    echo = bench_echo(count, rate_hz)
    rows = [
        _row("round trip: write -> applied -> state, one process", base, None),
        _row("round trip: write -> applied -> state, over Zenoh", rtt, b[0], lost=count - len(rtt)),
    ]
    if echo:
        rows.append(_row("round trip: Zenoh echo alone (no robot, no serve loop)", echo, b[0]))
    notes = [
        (
            f"target: added round trip p99 <= {ROUND_TRIP_TARGET_US / 1e3:g} ms on loopback: "
            f"{added_p99 / 1e3:.2f} ms ({_met(added_p99 <= ROUND_TRIP_TARGET_US)})"
        )
    ]
    return rows, notes


class _AppliedWatch:
    """A subscriber of the operator's own on the state key (on the session the remote robot shares):
    wakes when a state reports a command of ``sender`` applied (``applied_seq``)."""

    def __init__(self, zenoh: Any, sender: str):
        from xrtk.plugins.remote import schema
        from xrtk.plugins.remote.session import key, shared_session

        self._codec = schema.Codec(schema.State)
        self._kind = schema.State
        self._sender = sender
        self._applied = 0
        self._cv = threading.Condition()
        self._session = shared_session(zenoh)
        self._sub = self._session.declare_subscriber(key(zenoh, "bench", "state"), self._on)

    def _on(self, sample: Any) -> None:
        msg = self._codec.decode(sample.payload.to_bytes())
        if isinstance(msg, self._kind) and msg.driver == self._sender:
            with self._cv:
                self._applied = max(self._applied, msg.applied_seq)
                self._cv.notify_all()

    def wait(self, seq: int, timeout_s: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self._applied >= seq, timeout_s)

    def close(self) -> None:
        from xrtk.plugins.remote.session import release_session

        self._sub.undeclare()
        release_session(self._session)


# --- the command -----------------------------------------------------------------------------------
def run(args: Any) -> dict:
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    parts = {
        "round-trip": lambda: bench_round_trip(args.commands, args.rate),
        "fanout": lambda: bench_fanout(args.frames, args.xr_rate, args.subscribers),
        "video": lambda: bench_video(args.video_seconds, args.video_width, args.video_height, args.video_fps),
    }
    for name in args.cases.split(","):
        r, n = parts[name]()
        rows += r
        notes += n
    return {
        "rows": rows,
        "columns": ["case", "median_us", "p99_us", "vs_baseline", "n", "received", "lost"],
        "notes": notes,
        "machine": machine_description(),
    }


def _cases(text: str) -> str:
    known = ("round-trip", "fanout", "video")
    for c in text.split(","):
        if c not in known:
            raise argparse.ArgumentTypeError(f"unknown case {c!r}; choose from: {', '.join(known)}")
    return text


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: subscriber counts, comma-separated (1,2,4)") from None
    if not counts or min(counts) < 1 or max(counts) > 16:
        raise argparse.ArgumentTypeError(f"{text!r}: each count 1..16")
    return counts


def add_arguments(parser: Any) -> None:
    parser.add_argument(
        "--cases", type=_cases, default="round-trip,fanout,video", help="which cases, comma-separated"
    )
    parser.add_argument(
        "--commands", type=at_least(1), default=1000, help="round trips measured (default 1000)"
    )
    parser.add_argument("--rate", type=float, default=90.0, help="the served robot's rate (Hz, default 90)")
    parser.add_argument(
        "--frames", type=at_least(1), default=1000, help="XR frames per fan-out case (default 1000)"
    )
    parser.add_argument(
        "--subscribers",
        type=_counts,
        default=(1, 2, 4),
        help="fan-out cases, comma-separated (default 1,2,4)",
    )
    parser.add_argument(
        "--xr-rate", type=float, default=200.0, help="XR frames per second published (default 200)"
    )
    parser.add_argument("--video-seconds", type=float, default=5.0, help="seconds per video path (default 5)")
    parser.add_argument("--video-width", type=int, default=1280, help="side-by-side width (default 1280)")
    parser.add_argument("--video-height", type=int, default=480, help="height (default 480)")
    parser.add_argument("--video-fps", type=float, default=30.0, help="camera fps (default 30)")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "remote",
            "the Zenoh link on loopback: command round trip, XR fan-out (1/2/4 subscribers), video forwarding",
            run,
            add_arguments,
        )
    ]
