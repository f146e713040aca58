"""``xrtk video test`` (a loopback stream with per-stage latency) and ``xrtk bench video``.

Both use the shipped pieces unchanged: the ``synthetic`` video source in a :class:`VideoHub`, the
``headset`` sink on 127.0.0.1, and :class:`StreamReceiver` playing the headset (OPEN_CAMERA, then
receive and decode with PyAV). Latency is read from the pixels: the synthetic pattern carries each
frame's capture time (``time.monotonic_ns``, one clock for every process of the machine), so the
receiver measures capture -> decoded frame exactly, even in another process.

The benchmark runs the receiver in a separate process (as the headset is a separate device; it
also keeps the decoder off the sender's GIL) and measures a JPEG-over-TCP baseline (cv2 quality 80,
one 4-byte big-endian length + JPEG per frame, what Open-TeleVision-style stacks send) in the same
run with the same frames.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing as mp
import os
import socket
import threading
import time
from typing import Any

import numpy as np

from xrtk.errors import ConfigError, DeviceError
from xrtk.hookspecs import Benchmark, Command, hookimpl
from xrtk.interfaces import BuildContext, VideoFrame, VideoSink
from xrtk.progress import Progress
from xrtk.stats import format_table, machine_description
from xrtk.video import VideoHub

log = logging.getLogger("xrtk.video.test")

#: --cases name -> (label, width, height, fps, bitrate): the paper's comparison setting and the PICO 4 Ultra stereo size
BENCH_CASES = {
    "720p": ("720p SBS", 1280, 720, 60, 1_000_000),
    "810p": ("2160x810 SBS", 2160, 810, 60, 4_000_000),
}
MAX_SIDE = 8192  # the largest frame side a headset may request (CameraRequest.problems)
MAX_DURATION_S = 3600.0


def _ms(ns: float) -> float:
    return round(float(ns) / 1e6, 2)


def _seconds_issue(flag: str, value: float, lo: float, hi: float, lo_allowed: bool) -> list[str]:
    ok = math.isfinite(value) and (value >= lo if lo_allowed else value > lo) and value <= hi
    rel = "<=" if lo_allowed else "<"
    return [] if ok else [f"{flag} {value:g}: must be {lo:g} {rel} seconds <= {hi:g}"]


def _range_issue(flag: str, value: int, lo: int, hi: int, even: bool = False) -> list[str]:
    valid = f"{lo}..{hi}" + (", even (H.264 4:2:0 halves the chroma)" if even else "")
    if not lo <= value <= hi:
        return [f"{flag} {value}: out of range; valid: {valid}"]
    if even and value % 2:
        return [f"{flag} {value}: odd; valid: {valid}"]
    return []


def check_video_test_args(args: argparse.Namespace) -> None:
    """One line per bad option of ``xrtk video test`` (ConfigError), before anything starts."""
    min_w = 320 if args.layout == "sbs" else 160  # the pixel code needs eye images of 160x180 or more
    issues = _range_issue("--width", args.width, min_w, MAX_SIDE, even=True)
    issues += _range_issue("--height", args.height, 180, MAX_SIDE, even=True)
    issues += _range_issue("--fps", args.fps, 1, 240)
    issues += _range_issue("--bitrate", args.bitrate, 10_000, 500_000_000)
    issues += _seconds_issue("--duration", args.duration, 0, MAX_DURATION_S, lo_allowed=False)
    if issues:
        raise ConfigError(issues)


def bench_case_keys(cases: str) -> list[str]:
    """The ``--cases`` list as BENCH_CASES keys; ConfigError naming the valid ones otherwise."""
    if cases == "all":
        return list(BENCH_CASES)
    keys = cases.split(",")
    unknown = [k for k in keys if k not in BENCH_CASES]
    if unknown:
        raise ConfigError(
            f"--cases {cases!r}: unknown case {', '.join(k or repr(k) for k in unknown)}; "
            f"choose from: all, {', '.join(BENCH_CASES)} (comma-separated)"
        )
    return [k for k in BENCH_CASES if k in keys]


def check_bench_args(args: argparse.Namespace) -> list[str]:
    """The cases to run; ConfigError with one line per bad option of ``xrtk bench video``."""
    issues = _seconds_issue("--duration", args.duration, 0, MAX_DURATION_S, lo_allowed=False)
    issues += _seconds_issue("--warmup", args.warmup, 0, 60, lo_allowed=True)
    issues += _range_issue("--rounds", args.rounds, 1, 100)
    try:
        keys = bench_case_keys(args.cases)
    except ConfigError as exc:
        issues += exc.issues
    if issues:
        raise ConfigError(issues)
    return keys


def _start_pipeline(
    width: int,
    height: int,
    fps: float,
    layout: str,
    timing_records: int = 0,
    extra_sink: VideoSink | None = None,
):
    from xrtk.devices.video.headset import HeadsetSink, HeadsetSinkSettings
    from xrtk.devices.video.sources import SyntheticVideoSettings, SyntheticVideoSource

    hub = VideoHub()
    src = SyntheticVideoSource(SyntheticVideoSettings(width=width, height=height, fps=fps, layout=layout))  # type: ignore[arg-type]
    src.name = "synthetic"
    hub.add_source("synthetic", src)
    if extra_sink is not None:
        sink: Any = extra_sink
    else:
        sink = HeadsetSink(
            HeadsetSinkSettings(bind="127.0.0.1", port=0, timing_records=timing_records),
            BuildContext(video=hub),
        )
        sink.name = "headset"
    hub.add_sink(sink)
    src.connect()
    sink.connect()
    return hub, src, sink


# --- xrtk video test ---------------------------------------------------------------------------
def _add_test_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="video_command", metavar="SUBCOMMAND")
    t = sub.add_parser(
        "test", help="stream the synthetic source to a loopback headset and print per-stage latency"
    )
    t.add_argument(
        "--width",
        type=int,
        default=1280,
        help="frame width (both eyes), even, 320..8192 (mono 160..); default 1280",
    )
    t.add_argument("--height", type=int, default=720, help="frame height, even, 180..8192; default 720")
    t.add_argument("--fps", type=int, default=60, help="frames per second, 1..240; default 60")
    t.add_argument(
        "--bitrate", type=int, default=1_000_000, help="bit/s the loopback headset asks for, 10000..500000000"
    )
    t.add_argument("--duration", type=float, default=5.0, help="seconds to stream, up to 3600 (default 5)")
    t.add_argument("--layout", choices=("sbs", "mono"), default="sbs")
    t.set_defaults(func=cmd_video_test)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def run_video_test(
    width: int = 1280,
    height: int = 720,
    fps: int = 60,
    bitrate: int = 1_000_000,
    duration: float = 5.0,
    layout: str = "sbs",
    warmup_s: float = 0.5,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run the loopback stream in this process; return per-stage latencies and counters."""
    from xrtk.devices.video.codec import NAL_NAMES, nal_types
    from xrtk.devices.video.loopback import StreamReceiver

    n_expected = int(duration * fps) + 64
    hub, _src, sink = _start_pipeline(width, height, fps, layout, timing_records=n_expected)
    rx = StreamReceiver(max_records=n_expected)
    try:
        hub.start()
        rx.request(
            "127.0.0.1", sink.port, width=width, height=height, fps=fps, bitrate=bitrate, sbs=layout == "sbs"
        )
        if not rx.connected.wait(5.0) or not sink.streams:
            raise DeviceError(
                f"the headset sink did not connect back to the loopback headset: {sink.health()}"
            )
        stream = sink.streams[0]
        _stream_for(duration, progress)
        rx.close_camera()
        rx.ended.wait(2.0)  # the sink closes the video connection once the last frame is out
    finally:
        hub.stop()
        sink.close()
        rx.close()
    stages, dropped = _stage_latencies(stream.timings, rx.snapshot(), warmup_s)
    nals = [NAL_NAMES.get(n, str(n)) for n in nal_types(rx.first_chunk)]
    return {
        "rows": _stage_rows(stages),
        "frames_decoded": rx.decoded,
        "frames_measured": len(stages["total"]),
        "dropped": dropped,
        "unreadable": rx.unreadable,
        "decode_errors": rx.decode_errors,
        "first_access_unit": nals,
        "bytes_per_frame": round(rx.bytes / max(1, rx.chunks)),
        "stream": stream.health(),
    }


STAGES = ("capture", "queue", "convert", "encode", "send", "receive", "decode", "total")


def _stage_latencies(sent: list, received: list, warmup_s: float) -> tuple[dict[str, list[int]], int]:
    """Per stage, the ns each frame decoded after the warm-up spent in it (the sender's timing records
    joined with the headset's by frame number); and the frames missing among those decoded."""
    timings = {t.seq: t for t in sent}
    t_start = received[0].capture_ns + int(warmup_s * 1e9) if received else 0
    stages: dict[str, list[int]] = {k: [] for k in STAGES}
    for r in received:
        t = timings.get(r.seq)
        if t is None or r.capture_ns < t_start:
            continue
        stages["capture"].append(t.offered_ns - t.capture_ns)
        stages["queue"].append(t.taken_ns - t.offered_ns)
        stages["convert"].append(t.converted_ns - t.taken_ns)
        stages["encode"].append(t.encoded_ns - t.converted_ns)
        stages["send"].append(r.header_ns - t.encoded_ns)
        stages["receive"].append(r.received_ns - r.header_ns)
        stages["decode"].append(r.decoded_ns - r.received_ns)
        stages["total"].append(r.decoded_ns - r.capture_ns)
    seqs = sorted({r.seq for r in received if r.capture_ns >= t_start})
    dropped = (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0
    return stages, dropped


def _stage_rows(stages: dict[str, list[int]]) -> list[dict[str, Any]]:
    """One table row per stage: median, p99 and max in ms (empty for a stage without samples)."""
    rows = []
    for k, v in stages.items():
        a = np.asarray(v, dtype=float)
        rows.append(
            {
                "stage": k,
                "median_ms": _ms(np.median(a)) if a.size else "",
                "p99_ms": _ms(np.percentile(a, 99)) if a.size else "",
                "max_ms": _ms(a.max()) if a.size else "",
            }
        )
    return rows


def _stream_for(duration: float, progress: Progress | None) -> None:
    """Let the stream run ``duration`` seconds (the measurement window), a progress step per second."""
    t0 = time.monotonic()
    for k in range(1, math.ceil(duration) + 1):
        time.sleep(max(0.0, t0 + min(k, duration) - time.monotonic()))
        if progress is not None:
            progress.advance()


def cmd_video_test(args: argparse.Namespace) -> int:
    check_video_test_args(args)
    title = (
        f"xrtk video test: synthetic {args.width}x{args.height} {args.layout} @{args.fps} fps -> headset sink "
        f"(127.0.0.1) -> loopback headset, {args.bitrate / 1e6:g} Mbit/s, {args.duration:g} s"
    )
    with Progress(title, total=math.ceil(args.duration), unit="second") as bar:
        res = run_video_test(
            args.width,
            args.height,
            args.fps,
            args.bitrate,
            args.duration,
            args.layout,
            warmup_s=min(0.5, args.duration / 4),
            progress=bar,
        )
    print(title)
    print(format_table(res["rows"], ["stage", "median_ms", "p99_ms", "max_ms"]))
    print(
        f"frames decoded {res['frames_decoded']}, measured {res['frames_measured']}, dropped {res['dropped']}, "
        f"unreadable {res['unreadable']}, decode errors {res['decode_errors']}, "
        f"{res['bytes_per_frame']} bytes/frame"
    )
    print(f"first access unit: {' + '.join(res['first_access_unit'])}")
    print(
        "stages: capture = pattern drawn and handed to the sink; queue = waiting for the encoder thread; "
        "convert = RGB -> I420 (cv2); encode = libx264; send = socket write until the headset reads the chunk's "
        "length; receive = reading the chunk; decode = PyAV h264; total = capture -> decoded (from the pixel code)"
    )
    ok = res["frames_measured"] > 0 and res["decode_errors"] == 0
    return 0 if ok else 1


# --- xrtk bench video --------------------------------------------------------------------------
def _receiver_process(mode: str, conn: Any, params: dict) -> None:
    """Child process: play the headset (H.264) or the JPEG viewer; send back the records."""
    try:
        if mode == "h264":
            from xrtk.devices.video.loopback import StreamReceiver

            rx = StreamReceiver(max_records=params["max_records"])
            rx.request(
                "127.0.0.1",
                params["control_port"],
                width=params["width"],
                height=params["height"],
                fps=params["fps"],
                bitrate=params["bitrate"],
            )
            conn.send(("ready", None))
            cpu0 = time.process_time()
            conn.recv()  # "stop"
            cpu_s = time.process_time() - cpu0
            rx.close_camera()
            rx.close()
            recs = rx.snapshot()
            out = {
                "unreadable": rx.unreadable,
                "decode_errors": rx.decode_errors,
                "chunks": rx.chunks,
                "bytes": rx.bytes,
                "cpu_s": cpu_s,
            }
        else:
            out, recs = _jpeg_receive(conn, params)
        arr = np.array(
            [
                (r[0], r[1], r[2], r[3])
                if isinstance(r, tuple)
                else (r.seq, r.capture_ns, r.received_ns, r.decoded_ns)
                for r in recs
            ],
            dtype=np.int64,
        )
        conn.send(("done", (arr, out)))
    except Exception as exc:  # noqa: BLE001 - report to the parent instead of dying silently
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


def _jpeg_receive(conn: Any, params: dict) -> tuple[dict, list]:
    import cv2

    from xrtk.devices.video import protocol as P
    from xrtk.devices.video.pattern import read_code

    srv = socket.create_server(("127.0.0.1", 0))
    conn.send(("ready", srv.getsockname()[1]))
    cpu0 = time.process_time()
    srv.settimeout(10.0)
    sock, _ = srv.accept()
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    recs: list[tuple[int, int, int, int]] = []
    out = {"unreadable": 0, "decode_errors": 0, "chunks": 0, "bytes": 0}
    code_w = params["width"] // 2
    while True:
        try:
            data = P.read_chunk(sock)
        except (P.ConnectionClosed, OSError):
            break
        received = time.monotonic_ns()
        out["chunks"] += 1
        out["bytes"] += len(data) + 4
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        decoded = time.monotonic_ns()
        if img is None:
            out["decode_errors"] += 1
            continue
        code = read_code(img, code_w)
        if code is None:
            out["unreadable"] += 1
        else:
            recs.append((code[0], code[1], received, decoded))
    out["cpu_s"] = time.process_time() - cpu0
    sock.close()
    srv.close()
    return out, recs


class JpegSocketSink(VideoSink):
    """The baseline: RGB -> BGR -> JPEG (cv2, quality 80) -> one length-prefixed chunk over TCP, newest frame only."""

    def __init__(self, host: str, port: int, quality: int = 80):
        self.addr = (host, port)
        self.quality = quality
        self._cv = threading.Condition()
        self._pending: VideoFrame | None = None
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread = threading.Thread(target=self._run, name="xrtk-jpeg-baseline", daemon=True)
        self.sent = 0
        self.busy = 0

    def connect(self) -> None:
        self._sock = socket.create_connection(self.addr, timeout=5.0)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._thread.start()

    def put(self, frame: VideoFrame) -> None:
        with self._cv:
            if self._pending is not None:
                self.busy += 1
            self._pending = frame
            self._cv.notify()

    def _run(self) -> None:
        import cv2

        from xrtk.devices.video.protocol import chunk_header

        assert self._sock is not None
        while not self._stop.is_set():
            with self._cv:
                while self._pending is None and not self._stop.is_set():
                    self._cv.wait(0.5)
                frame, self._pending = self._pending, None
            if frame is None:
                continue
            ok, buf = cv2.imencode(
                ".jpg", cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.quality]
            )
            if not ok:
                continue
            data = buf.tobytes()
            try:
                self._sock.sendall(chunk_header(len(data)) + data)
            except OSError:
                return
            self.sent += 1

    def close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=3.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _receiver_reply(conn: Any, what: str) -> Any:
    """The receiver process's next ``(kind, payload)``: the payload, or DeviceError for none or an error."""
    if not conn.poll(30.0):
        raise DeviceError(f"the receiver process did not {what}")
    kind, payload = conn.recv()
    if kind == "error":
        raise DeviceError(f"receiver: {payload}")
    return payload


def _bench_one(
    transport: str, width: int, height: int, fps: int, bitrate: int, duration: float, warmup_s: float
) -> dict[str, Any]:
    """One round: the synthetic source over ``transport`` (h264 to the headset sink, or the JPEG
    baseline) to a receiver in its own process, measured for ``duration`` s after ``warmup_s``."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    n = int((duration + warmup_s + 2) * fps) + 64
    params = {"width": width, "height": height, "fps": fps, "bitrate": bitrate, "max_records": n}
    hub = src = sink = None
    proc = None
    try:
        if transport == "h264":
            hub, src, sink = _start_pipeline(width, height, fps, "sbs")
            params["control_port"] = sink.port
        proc = ctx.Process(target=_receiver_process, args=(transport, child, params), daemon=True)
        proc.start()
        if transport == "h264":
            hub.start()
        port = _receiver_reply(parent, "start")
        if transport == "jpeg":
            hub, src, sink = _start_pipeline(
                width, height, fps, "sbs", extra_sink=JpegSocketSink("127.0.0.1", port)
            )
            hub.start()
        t_begin = time.monotonic_ns()
        cpu0 = time.process_time()
        time.sleep(duration + warmup_s)  # the measurement window: the stream runs meanwhile
        t_end = time.monotonic_ns()
        cpu_sender = time.process_time() - cpu0
        health = sink.health()
        parent.send("stop")
        if transport == "jpeg":
            hub.stop()
            sink.close()
        arr, counters = _receiver_reply(parent, "report")
    finally:
        if hub is not None:
            hub.stop()
        if sink is not None:
            sink.close()
        if proc is not None:
            proc.join(timeout=10.0)
            if proc.is_alive():
                proc.terminate()
    window = (t_begin + int(warmup_s * 1e9), t_end)
    out = _round_result(arr, counters, window, (t_end - t_begin) / 1e9)
    out["encode_p50_us"] = _encode_p50_us(health) if transport == "h264" else None
    out["source_skipped"] = src.skipped if src is not None else 0
    out["cpu_s"] = cpu_sender + float(counters.get("cpu_s", 0.0))
    return out


def _round_result(arr: np.ndarray, counters: dict, window: tuple[int, int], seconds: float) -> dict[str, Any]:
    """The receiver's records (seq, capture, received, decoded ns) of frames captured in ``window``."""
    sel = arr[(arr[:, 1] >= window[0]) & (arr[:, 1] <= window[1])] if len(arr) else arr
    seqs = np.unique(sel[:, 0]) if len(sel) else np.zeros(0)
    return {
        "latency_ns": (sel[:, 3] - sel[:, 1]) if len(sel) else np.zeros(0, dtype=np.int64),
        "frames": len(seqs),
        "dropped": int(seqs[-1] - seqs[0] + 1 - len(seqs)) if len(seqs) else 0,
        "unreadable": int(counters["unreadable"]),
        "bytes": int(counters["bytes"]),
        "chunks": int(counters["chunks"]),
        "seconds": seconds,
        "load": os.getloadavg()[0],
    }


def _encode_p50_us(sink_health: dict[str, Any]) -> float | None:
    """The headset sink's median encode time of its (first live, else last ended) stream."""
    streams = sink_health.get("streams") or (sink_health.get("ended") or [{}])[-1:]
    return streams[0].get("stages_us", {}).get("encode", {}).get("p50_us")


def _aggregate(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One table row from the rounds of one case and transport."""
    lat = np.concatenate([p["latency_ns"] for p in parts]) if parts else np.zeros(0)
    frames = sum(p["frames"] for p in parts)
    chunks = sum(p["chunks"] for p in parts)
    enc = [p["encode_p50_us"] for p in parts if p["encode_p50_us"]]
    return {
        "frames": frames,
        "dropped": sum(p["dropped"] for p in parts),
        "unreadable": sum(p["unreadable"] for p in parts),
        "median_ms": _ms(np.median(lat)) if len(lat) else "",
        "p99_ms": _ms(np.percentile(lat, 99)) if len(lat) else "",
        "max_ms": _ms(lat.max()) if len(lat) else "",
        "encode_p50_ms": round(float(np.median(enc)) / 1000, 2) if enc else "",
        "cpu_ms_per_frame": round(sum(p["cpu_s"] for p in parts) * 1e3 / max(1, frames), 2),
        "kB_per_frame": round(sum(p["bytes"] for p in parts) / max(1, chunks) / 1024, 1),
        "Mbit_s": round(
            sum(p["bytes"] for p in parts) * 8 / 1e6 / max(1e-9, sum(p["seconds"] for p in parts)), 2
        ),
        "source_skipped": sum(p["source_skipped"] for p in parts),
        "load_1min": round(max(p["load"] for p in parts), 1) if parts else "",
    }


def _bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration",
        type=float,
        default=60.0,
        help="seconds measured per case and transport, up to 3600 "
        "(default 60, the issue's figure; use e.g. 5 for a quick look)",
    )
    parser.add_argument(
        "--warmup",
        type=float,
        default=1.0,
        help="seconds discarded at the start of each round, 0..60 (default 1)",
    )
    parser.add_argument("--cases", default="all", help=f"comma list of {','.join(BENCH_CASES)} (default all)")
    parser.add_argument("--no-jpeg", action="store_true", help="skip the JPEG-over-socket baseline")
    parser.add_argument(
        "--rounds",
        type=int,
        default=4,
        help="split --duration into this many rounds (1..100), alternating H.264 and JPEG (default 4)",
    )


def _bench_rows(
    keys: list[str], transports: tuple[str, ...], args: argparse.Namespace, bar: Progress
) -> list:
    rows = []
    rounds, per_round = args.rounds, args.duration / args.rounds
    for key in keys:
        label, w, h, fps, br = BENCH_CASES[key]
        parts: dict[str, list] = {t: [] for t in transports}
        for i in range(rounds):  # alternate the transports so both see the same machine load
            for transport in transports if i % 2 == 0 else transports[::-1]:
                part = _bench_one(transport, w, h, fps, br, per_round, args.warmup)
                parts[transport].append(part)
                median = f"{np.median(part['latency_ns']) / 1e6:.1f} ms" if len(part["latency_ns"]) else "-"
                bar.advance(note=f"{label} {_TRANSPORT_NOTE[transport]} round {i + 1}: median {median}")
        for transport in transports:
            name = f"H.264 headset sink, {br / 1e6:g} Mbit/s" if transport == "h264" else "JPEG q80 over TCP"
            rows.append({"case": f"{label} {w}x{h}@{fps}", "transport": name, **_aggregate(parts[transport])})
    return rows


_TRANSPORT_NOTE = {"h264": "H.264", "jpeg": "JPEG"}


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'s' * (n != 1)}"


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    keys = check_bench_args(args)
    transports = ("h264",) + (() if args.no_jpeg else ("jpeg",))
    rounds = args.rounds
    title = (
        f"xrtk bench video: {_plural(len(keys), 'case')} x {_plural(len(transports), 'transport')} x "
        f"{_plural(rounds, 'round')} of {args.duration / rounds:g} s (+{args.warmup:g} s warm-up each)"
    )
    with Progress(title, total=len(keys) * len(transports) * rounds, unit="round") as bar:
        rows = _bench_rows(keys, transports, args, bar)
    notes = [
        (
            "latency = capture (synthetic pattern drawn) -> frame decoded by the loopback headset in another process, "
            "read from the pixel code (one monotonic clock); dropped = gaps in the decoded frame numbers."
        ),
        (
            f"{args.duration:g} s measured per row, in {rounds} rounds alternating the transports, each after "
            f"{args.warmup:g} s warm-up. Target for 720p: median <= 8 ms, p99 <= 16 ms, 0 dropped."
        ),
        (
            "cpu_ms_per_frame = CPU time of sender + receiver process per decoded frame (less sensitive to other "
            "load than latency); load_1min = highest 1-minute load average seen during the row (2 cores)."
        ),
        (
            "Glass-to-glass for context (paper): XRoboToolkit 82-100.5 ms, Open-TeleVision 121.5 ms "
            "(camera exposure, WiFi and headset display included; not comparable to software-only figures)."
        ),
    ]
    for r in rows:
        if r["case"].startswith("720p") and r["transport"].startswith("H.264") and r["median_ms"] != "":
            ok = r["median_ms"] <= 8 and r["p99_ms"] <= 16 and r["dropped"] == 0
            notes.append(
                f"720p target {'met' if ok else 'MISSED'}: median {r['median_ms']} ms, p99 {r['p99_ms']} ms, "
                f"dropped {r['dropped']}"
            )
    return {
        "rows": rows,
        "columns": [
            "case",
            "transport",
            "frames",
            "dropped",
            "unreadable",
            "median_ms",
            "p99_ms",
            "max_ms",
            "encode_p50_ms",
            "cpu_ms_per_frame",
            "kB_per_frame",
            "Mbit_s",
            "source_skipped",
            "load_1min",
        ],
        "notes": notes,
        "machine": machine_description(),
    }


@hookimpl
def xrtk_cli_commands() -> list[Command]:
    return [
        Command(
            "video",
            "video tools: `xrtk video test` streams to a loopback headset and prints latency",
            _add_test_arguments,
            lambda args: 2,
        )
    ]


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "video",
            "H.264 to a loopback headset vs JPEG over TCP: capture-to-decoded latency",
            run_bench,
            _bench_arguments,
        )
    ]
