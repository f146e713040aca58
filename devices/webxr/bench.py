"""``xrtk bench webxr``: the WebXR page's tracking and video latency beside the app path's, in one run.

Everything runs on this machine over loopback, the page in one headless chromium (Debian's, with a
software WebGL) with Meta's IWER emulating a Quest 3 (:mod:`xrtk.devices.webxr.emulate`):

* **tracking**, webxr: the default pipeline (MuJoCo dual UR5e, arm IK with placo, ``loop.sync: xr``)
  with ``xr: {type: webxr}``; the page sends one tracking message per XR frame, both grips held.
  Latency = the moment the loop's tick first gets the frame from ``latest()`` (wall clock) - the
  page's timestamp in the message (``performance.timeOrigin + performance.now()``, the same wall
  clock on one machine). Baseline: the app path, as ``xrtk bench latency`` measures it (the ``pico``
  source fed by the XRoboToolkit emulator in its own process): the emulator's ``sendall`` -> the tick
  that first got the frame. Target: webxr p99 <= 3 ms.
* **video**, webxr: the synthetic 1280x720 side-by-side pattern at 60 fps through the ``webxr`` sink
  to the page in VR: server send (the header's stamp, right after encoding) -> the page drew the
  frame in its XR frame loop (and -> decoded), from the page's reports. Baseline: the same source
  through the ``headset`` sink to a loopback headset in its own process (TCP, decoding with PyAV, the
  receiver of ``xrtk bench video``): send (encoding done) -> decoded. Target: webxr send -> drawn
  within 1.5x of the baseline's median. The page's draw waits for its next XR frame (up to a
  display period); a receiver that only decodes has no such wait: the rows show both.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from xrtk.argtypes import positive_seconds
from xrtk.errors import DeviceError
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.interfaces import XRSource
from xrtk.stats import machine_description, percentiles_us
from xrtk.types import XRFrame

TARGET_TRACKING_P99_US = 3000.0
TARGET_VIDEO_RATIO = 1.5
WIDTH, HEIGHT, FPS, BITRATE = 1280, 720, 60, 4_000_000
WAIT_S = 120.0  # a bound for the page and the pipeline to come up, not a measurement
PAGE_SERVER = "{type: webxr, bind: 127.0.0.1, port: 0, tls: false, qr_code: false}"


# -- tracking ---------------------------------------------------------------------------------------


class SeenProbe(XRSource):
    """The pipeline's XR source, noting when ``latest()`` (the tick) first returned each frame
    (wall clock ns) and the frame's page timestamp (``device_stamp_ns``)."""

    def __init__(self, inner: XRSource):
        self.inner = inner
        self.live, self.signals_frames = inner.live, inner.signals_frames
        self.seen: dict[int, tuple[int, int]] = {}

    def connect(self) -> None:
        self.inner.connect()

    def close(self) -> None:
        self.inner.close()

    def latest(self) -> XRFrame | None:
        frame = self.inner.latest()
        if frame is not None and frame.seq not in self.seen:
            self.seen[frame.seq] = (time.time_ns(), frame.device_stamp_ns)
        return frame

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        return self.inner.wait_frame(after, timeout_s)

    def release_headset(self) -> str | None:
        return self.inner.release_headset()

    def health(self) -> dict[str, Any]:
        return self.inner.health()


@contextlib.contextmanager
def running_loop(pipe: Any) -> Iterator[Any]:
    """``pipe``'s ControlLoop in a thread until the block ends (then stopped)."""
    from xrtk.loop import ControlLoop

    loop = ControlLoop(pipe)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            loop.run(None, install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors.append(exc)

    t = threading.Thread(target=run, name="xrtk-bench-loop", daemon=True)
    t.start()
    try:
        _wait(lambda: loop.ticks > 0 or errors, "the loop's first tick")
        if errors:
            raise errors[0]
        yield loop
    finally:
        loop.stop("benchmark done")
        t.join(60.0)
    if errors:
        raise errors[0]


def _wait(pred: Any, what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise DeviceError(f"bench webxr: {what} did not happen within {timeout:g} s")
        time.sleep(0.02)


def tracking_webxr(browser: Any, seconds: float, warmup_s: float) -> dict[str, Any]:
    """The default pipeline driven by the page in VR for ``warmup_s + seconds``; the latencies (ns) of
    the frames the page sent in the last ``seconds``."""
    from xrtk.devices.webxr import emulate
    from xrtk.devices.webxr.server import WebXRServer
    from xrtk.pipeline import build_pipeline, load_pipeline

    pipe = build_pipeline(
        load_pipeline("default", [f"xr={PAGE_SERVER}", "loop={sync: xr, start_timeout_s: 0}"])
    )
    probe = SeenProbe(pipe.xr)
    pipe.xr = probe
    with running_loop(pipe) as loop:
        server = WebXRServer.current()
        assert server is not None
        page = emulate.open_xr_page(browser, server.url)
        try:
            page.set_headset((0.0, 1.6, 0.0))
            for side, x in (("left", -0.2), ("right", 0.2)):
                page.set_controller(side, (x, 1.2, -0.35), (0, 0, 0, 1), buttons={"squeeze": 1.0})
            page.enter_vr()
            start = time.time_ns() + int(warmup_s * 1e9)
            end = start + int(seconds * 1e9)
            _wait(lambda: time.time_ns() > end, "the measurement", seconds + warmup_s + WAIT_S)
            sent = page.page.evaluate("() => window.xrtk.state.sent")
        finally:
            page.close()
        summary_loop = loop.pacing()
    lat = [seen - stamp for seen, stamp in probe.seen.values() if start <= stamp < end]
    return {"latency_ns": np.array(lat, dtype=np.int64), "sent": sent, "loop": summary_loop}


def tracking_app(seconds: float, warmup_s: float, seed: int) -> dict[str, Any]:
    """``xrtk bench latency``'s synchronised case: emulator sendall -> the tick that first got the frame."""
    from xrtk.devices.xrobotoolkit.latency_bench import run_case

    r = run_case("xr", seconds, warmup_s, seed)
    seg = r["segments"]
    return {"latency_ns": seg["socket_to_frame"] + seg["frame_to_tick"], "loop": r["summary"]["loop"]}


# -- video ------------------------------------------------------------------------------------------


def _synthetic_hub(sink_factory: Any) -> tuple[Any, Any, Any]:
    from xrtk.devices.video.sources import SyntheticVideoSettings, SyntheticVideoSource
    from xrtk.interfaces import BuildContext
    from xrtk.video import VideoHub

    hub = VideoHub()
    src = SyntheticVideoSource(SyntheticVideoSettings(width=WIDTH, height=HEIGHT, fps=FPS, layout="sbs"))
    src.name = "synthetic"
    hub.add_source("synthetic", src)
    sink = sink_factory(BuildContext(video=hub))
    hub.add_sink(sink)
    src.connect()
    return hub, src, sink


def video_webxr(browser: Any, frames: int, warmup: int) -> dict[str, Any]:
    """The pattern through the ``webxr`` sink to the page in VR; per frame after ``warmup`` frames:
    send -> received, decoded, drawn (ns, from the page's reports)."""
    from xrtk.devices.webxr import emulate
    from xrtk.devices.webxr.server import WebXRServer, WebXRServerSettings
    from xrtk.devices.webxr.video import WebXRVideoSettings, WebXRVideoSink

    server = WebXRServer.acquire(WebXRServerSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False))
    settings = WebXRVideoSettings(
        width=WIDTH, height=HEIGHT, fps=FPS, bitrate=BITRATE, timing_records=frames + warmup + 64
    )
    hub = sink = None
    try:
        hub, _, sink = _synthetic_hub(lambda ctx: WebXRVideoSink(settings, ctx))
        sink.name = "webxr"
        sink.connect()
        hub.start()
        page = emulate.open_xr_page(browser, server.url)
        try:
            page.enter_vr()
            _wait(
                lambda: sink.streams and len(sink.streams[0].records) >= frames + warmup, "the page's reports"
            )
            stats = page.page.evaluate("() => ({...xrtkVideo.stats})")
            stream = sink.streams[0]
            health = stream.health()
        finally:
            page.close()
    finally:
        if hub is not None:
            hub.stop()
        if sink is not None:
            sink.close()
        server.release()
    rec = np.array(list(stream.records)[warmup : warmup + frames], dtype=np.int64)
    drawn = rec[:, 3][rec[:, 3] >= 0]
    return {
        "received_ns": rec[:, 1],
        "decoded_ns": rec[:, 2],
        "drawn_ns": drawn,
        "page": stats,
        "health": health,
    }


def video_app(frames: int, warmup: int) -> dict[str, Any]:
    """The pattern through the ``headset`` sink to a loopback headset in its own process (PyAV);
    per frame after ``warmup``: send (encoding done) -> decoded (ns)."""
    from xrtk.devices.video.commands import _receiver_process, _receiver_reply
    from xrtk.devices.video.headset import HeadsetSink, HeadsetSinkSettings

    n = frames + warmup + 64
    hub, _, sink = _synthetic_hub(
        lambda ctx: HeadsetSink(HeadsetSinkSettings(bind="127.0.0.1", port=0, timing_records=n), ctx)
    )
    sink.name = "headset"
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    params = {
        "width": WIDTH,
        "height": HEIGHT,
        "fps": FPS,
        "bitrate": BITRATE,
        "max_records": n,
        "control_port": 0,
    }
    proc = None
    try:
        sink.connect()
        params["control_port"] = sink.port
        proc = ctx.Process(target=_receiver_process, args=("h264", child, params), daemon=True)
        proc.start()
        hub.start()
        _receiver_reply(parent, "start")
        _wait(
            lambda: sink.streams and len(sink.streams[0].timings) >= frames + warmup, "the headset's frames"
        )
        timings = list(sink.streams[0].timings)
        parent.send("stop")
        arr, _counters = _receiver_reply(parent, "report")
    finally:
        hub.stop()
        sink.close()
        if proc is not None:
            proc.join(10.0)
            if proc.is_alive():
                proc.terminate()
    sent = {t.seq: t.encoded_ns for t in timings[warmup : warmup + frames]}
    lat = [int(dec) - sent[int(seq)] for seq, _cap, _rx, dec in arr if int(seq) in sent]
    return {"decoded_ns": np.array(lat, dtype=np.int64), "sent": len(sent)}


# -- the benchmark ----------------------------------------------------------------------------------


def _row(case: str, ns: np.ndarray, base: np.ndarray | None, target: str = "") -> dict[str, Any]:
    s = percentiles_us(ns)
    b = percentiles_us(base) if base is not None else None
    return {
        "case": case,
        "n": s["n"],
        "median_us": s["median_us"],
        "p99_us": s["p99_us"],
        "vs_baseline": round(s["median_us"] / b["median_us"], 3) if b and b["median_us"] else "",
        "target": target,
    }


def rows_and_notes(results: dict[str, dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    wt, at = results["tracking_webxr"]["latency_ns"], results["tracking_app"]["latency_ns"]
    wv, av = results["video_webxr"], results["video_app"]["decoded_ns"]
    rows = [
        _row("tracking: webxr page -> frame the loop sees", wt, at, f"p99 <= {TARGET_TRACKING_P99_US:g} us"),
        _row("tracking: app path (pico, TCP) send -> frame the loop sees (baseline)", at, None),
        _row(
            f"video {WIDTH}x{HEIGHT} sbs: webxr send -> drawn in XR",
            wv["drawn_ns"],
            av,
            f"<= {TARGET_VIDEO_RATIO:g}x baseline",
        ),
        _row("  webxr send -> decoded (WebCodecs)", wv["decoded_ns"], av),
        _row("  webxr send -> received by the page", wv["received_ns"], av),
        _row(f"video {WIDTH}x{HEIGHT} sbs: app path send -> decoded (PyAV headset, baseline)", av, None),
    ]
    track, video = rows[0], rows[2]

    def verdict(ok: bool) -> str:
        return "met" if ok else "MISSED"

    ratio = video["vs_baseline"] or 0.0
    notes = [
        (
            f"target tracking p99 <= {TARGET_TRACKING_P99_US:g} us: "
            f"{verdict(0 < track['p99_us'] <= TARGET_TRACKING_P99_US)} ({track['p99_us']} us)"
        ),
        (
            f"target video send -> drawn within {TARGET_VIDEO_RATIO:g}x of the app path's send -> decoded: "
            f"{verdict(0 < ratio <= TARGET_VIDEO_RATIO)} ({ratio}x at the median)"
        ),
    ]
    page = wv["page"]
    notes.append(
        f"page: codec {page['codec']}, {page['decoded']} decoded, {page['drawnXR']} drawn in XR, "
        f"{page['notDrawn']} decoded but replaced before a draw, {page['errors']} decoder errors"
    )
    notes.append(
        "tracking: the page's timestamp and the loop's reading share the wall clock (one machine); "
        "video: send = the header's stamp right after encoding (webxr) / the end of encoding (headset "
        "sink); drawn = the page's XR frame callback issued the frame's draw (WebGL commands; the "
        "compositor and the display come after). The machine's load moves every figure: compare the "
        "rows of one run."
    )
    return rows, notes


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    from xrtk.devices.webxr import emulate
    from xrtk.plugins.console import headless

    try:
        emulate.iwer_bundle()  # a clear error before anything starts when IWER is not installed
    except FileNotFoundError as exc:
        raise DeviceError(f"bench webxr: {exc}") from None
    results: dict[str, dict[str, Any]] = {}
    with headless.launch() as browser:
        results["tracking_webxr"] = tracking_webxr(browser, args.seconds, args.warmup)
        results["video_webxr"] = video_webxr(browser, args.frames, args.warmup_frames)
    results["tracking_app"] = tracking_app(args.seconds, args.warmup, args.seed)
    results["video_app"] = video_app(args.frames, args.warmup_frames)
    rows, notes = rows_and_notes(results)
    notes.append(f"loop (webxr tracking): {results['tracking_webxr']['loop']}")
    try:
        load = "load average %.2f %.2f %.2f" % os.getloadavg()  # noqa: UP031
    except OSError:
        load = ""
    return {
        "rows": rows,
        "columns": ["case", "n", "median_us", "p99_us", "vs_baseline", "target"],
        "notes": notes,
        "machine": f"{machine_description()}, {load}",
    }


def _frames(text: str) -> int:
    n = int(text)
    if not 10 <= n <= 100_000:
        raise argparse.ArgumentTypeError(f"{n}: valid 10..100000")
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--seconds", type=positive_seconds, default=5.0, help="measured tracking seconds per path (default 5)"
    )
    p.add_argument(
        "--warmup", type=positive_seconds, default=1.0, help="tracking seconds before measuring (default 1)"
    )
    p.add_argument("--frames", type=_frames, default=300, help="measured video frames per path (default 300)")
    p.add_argument("--warmup-frames", type=int, default=60, help="video frames before measuring (default 60)")
    p.add_argument("--seed", type=int, default=1, help="seed of the app path's network delay (default 1)")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "webxr",
            "the WebXR page (headless chromium, emulated Quest 3) vs the app path: tracking to the loop, "
            "720p stereo video send to draw",
            run_bench,
            add_arguments,
        )
    ]
