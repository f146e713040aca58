"""Video sink ``webxr``: the pipeline's video to the WebXR page, over the page server's ``/ws/video``.

The page (``page/video.js``) opens ``/ws/video`` on the WebXR server the ``webxr`` XR source runs
(one server per bind:port in a process: :class:`xrtk.devices.webxr.server.WebXRServer`; the token and
origin are checked there) and says hello: which codec it decodes (``h264`` with WebCodecs, or ``jpeg``
when its browser has no H.264 ``VideoDecoder``), the fps it wants and, optionally, which camera.
Each page then gets a :class:`PageStream`: the headset sink's :class:`~xrtk.devices.video.headset.
HeadsetStream` (one pending frame, frames dropped before encoding when the encoder is busy or more
than ``max_queued_bytes`` wait for the page, the fps cap, the stall timeout) writing to the WebSocket
instead of a TCP socket. So the page receives the very H.264 stream a headset gets: libx264
constrained baseline, Annex-B, SPS/PPS in band before every IDR, one access unit per message.

Binary messages (sink -> page), little-endian: :data:`HEADER` (magic ``XV``, version, flags:
1 keyframe, 2 JPEG, 4 side by side; seq; the server's send time in epoch us; width; height; the
camera's index in the hello reply's ``cameras``) and the access unit (or JPEG). Text messages are
JSON: the sink's ``hello`` reply, ``ping`` (the page answers ``pong`` with its own clock: the offset
between the clocks and the round trip are estimated from the fastest of the recent exchanges), and
from the page ``decoded`` (the seq of each frame as it is decoded: while ``max_decoding`` frames are
still undecoded, new frames are skipped before encoding, so a page whose decoder cannot keep up -- a
software decoder on a busy machine -- sees fewer frames, never older ones), ``keyframe`` (its decoder
needs an IDR), ``fps`` and ``report``: per frame its seq, and when the page received, decoded and drew it. The sink turns those into the stages after ``send``:
``deliver`` (send -> received), ``decode`` and ``draw``, and the totals send -> decoded and send ->
drawn, in ``health()`` (the console's video plot and the run summary show them). A page on loopback
shares the server's clock; for any other page the times are moved by the estimated offset (its error
is at most half the round trip).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import ipaddress
import json
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import cv2

from xrtk.devices.video import protocol as P
from xrtk.devices.video.headset import (
    HeadsetSinkSettings,
    HeadsetStream,
    StreamFanOut,
    StreamStopped,
    socket_queued_bytes,
)
from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, VideoFrame, VideoSink
from xrtk.settings import setting
from xrtk.stats import LatencyHistogram
from xrtk.video import EncodedFrame

log = logging.getLogger("xrtk.webxr.video")

PATH = "/ws/video"
#: magic, version, flags, seq, server send time (epoch us), width, height, camera index, pad
HEADER = struct.Struct("<2sBBIQHHBx")
MAGIC, VERSION = b"XV", 1
KEYFRAME, JPEG, SBS = 1, 2, 4
CODECS = ("h264", "jpeg")
#: the WebCodecs codec string of the encoder's output (constrained baseline, level 3.1)
CODEC_STRING = "avc1.42E01F"
MAX_TEXT_BYTES = 16 * 1024  # a report (100 ms of frames) is well under 2 kB
REPORTS_KEPT = 512  # frames whose send time is remembered for the page's report
PING_INTERVAL_S = 0.5
#: what health()["latency_us"] holds: the software part of glass-to-glass, from the page's reports
LATENCIES = ("send_to_decoded", "send_to_drawn", "capture_to_drawn")
PINGS_KEPT = 16


@dataclass
class WebXRVideoSettings:
    """The page's stream: size, rate and bitrate as a headset would ask for them."""

    cameras: list[str] = setting(
        doc="video sources a page may watch, the first by default ([]: every source this sink receives, "
        "the first to deliver a frame by default)",
        factory=list,
    )
    width: int = setting(
        1280, "streamed width in pixels (both eyes for side by side), even", min=16, max=8192
    )
    height: int = setting(720, "streamed height in pixels, even", min=16, max=8192)
    fps: int = setting(60, "frames per second asked of the source (a page may ask for less)", min=1, max=240)
    bitrate: int = setting(4_000_000, "H.264 bit/s", min=10_000, max=500_000_000)
    idr_interval: int = setting(60, "frames between IDR frames (SPS/PPS repeat there)", min=1, max=3600)
    qp_max: int = setting(45, "highest quantiser (as the headset sink's)", min=10, max=51)
    encoder_threads: int = setting(1, "x264 sliced threads per page", min=1, max=8)
    jpeg_quality: int = setting(80, "JPEG quality for pages without WebCodecs H.264", min=1, max=100)
    max_pages: int = setting(4, "pages streamed to at once", min=1, max=64)
    max_decoding: int = setting(
        2,
        "frames sent but not yet decoded by the page (it acknowledges each); more and frames are skipped "
        "before encoding, so a page whose decoder lags never queues (0: no limit)",
        min=0,
    )
    max_queued_bytes: int = setting(
        0,
        "skip frames while more than this waits for the page (0: 100 ms of bitrate, at least 64 kB)",
        min=0,
    )
    stall_timeout_s: float = setting(3.0, "drop a page that takes no byte for this long", min=0.05)
    hello_timeout_s: float = setting(10.0, "a page must say hello within this long", min=0.1)
    timing_records: int = setting(
        0, "keep the page's per-frame times of the last N frames per page (for xrtk bench webxr)", min=0
    )

    def __post_init__(self) -> None:
        if self.width % 2 or self.height % 2:
            raise ValueError(f"width and height must be even (H.264 4:2:0), got {self.width}x{self.height}")

    def stream_settings(self) -> HeadsetSinkSettings:
        """The settings a :class:`HeadsetStream` reads, from these."""
        return HeadsetSinkSettings(
            idr_interval=self.idr_interval,
            bitrate=self.bitrate,
            encoder_threads=self.encoder_threads,
            qp_max=self.qp_max,
            max_queued_bytes=self.max_queued_bytes,
            stall_timeout_s=self.stall_timeout_s,
            connect_timeout_s=1.0,
        )


def pack_header(
    seq: int, send_us: int, width: int, height: int, camera: int, *, keyframe: bool, jpeg: bool, sbs: bool
) -> bytes:
    flags = (KEYFRAME if keyframe else 0) | (JPEG if jpeg else 0) | (SBS if sbs else 0)
    return HEADER.pack(MAGIC, VERSION, flags, seq & 0xFFFFFFFF, send_us, width, height, camera)


def unpack_header(data: bytes) -> dict[str, Any]:
    """The header of a binary message as a dict (tests and receivers in Python)."""
    magic, version, flags, seq, send_us, w, h, cam = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not a version-{VERSION} xrtk video message: {data[:4].hex(' ')}")
    return {
        "seq": seq,
        "send_us": send_us,
        "width": w,
        "height": h,
        "camera": cam,
        "keyframe": bool(flags & KEYFRAME),
        "jpeg": bool(flags & JPEG),
        "sbs": bool(flags & SBS),
    }


def epoch_us() -> int:
    return time.time_ns() // 1000


class JpegEncoder:
    """The fallback for a browser without WebCodecs H.264: every frame one JPEG (cv2)."""

    def __init__(self, quality: int):
        self.params = [cv2.IMWRITE_JPEG_QUALITY, quality]

    def request_idr(self) -> None:
        """Every JPEG stands alone."""

    def encode(self, bgr: Any, capture_ns: int | None = None) -> list[bytes]:
        ok, buf = cv2.imencode(".jpg", bgr, self.params)
        return [buf.tobytes()] if ok else []


class PageLink:
    """The WebSocket of one page as a stream's transport: :meth:`send` (any thread) hands bytes to one
    sender task on the server's loop, in order; :meth:`queued` is what the page has not taken yet
    (handed but not yet written, plus the socket's send queue)."""

    def __init__(self, conn: Any, loop: asyncio.AbstractEventLoop):
        self.conn, self.loop = conn, loop
        self.queue: asyncio.Queue[bytes] = asyncio.Queue()
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self._pending = 0
        self._sock = None
        transport = getattr(conn, "transport", None)
        if transport is not None:
            self._sock = transport.get_extra_info("socket")

    def send(self, data: bytes) -> None:
        if self.closed.is_set():
            raise StreamStopped()
        with self._lock:
            self._pending += len(data)
        try:
            self.loop.call_soon_threadsafe(self.queue.put_nowait, data)
        except RuntimeError:  # the loop is closed: the server stopped
            self.closed.set()
            raise StreamStopped() from None

    def queued(self) -> int:
        with self._lock:
            pending = self._pending
        return pending + (socket_queued_bytes(self._sock) if self._sock is not None else 0)

    async def pump(self) -> None:
        """Write what :meth:`send` handed over, until the page goes (runs on the server's loop)."""
        try:
            while True:
                data = await self.queue.get()
                try:
                    await self.conn.send(data)
                finally:
                    with self._lock:
                        self._pending -= len(data)
        except Exception:  # noqa: BLE001 - the page closed: the stream ends at its next send
            pass
        finally:
            self.closed.set()

    def shutdown(self, how: int = 0) -> None:
        """Stop accepting bytes; the stream stops at its next send."""
        self.closed.set()

    def close(self) -> None:
        """The stream ended: close the page's WebSocket too (its handler then returns)."""
        self.closed.set()
        if self.loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: so did the socket
            self.loop.call_soon_threadsafe(lambda: asyncio.ensure_future(self.conn.close()))


class PageStream(HeadsetStream):
    """One page: the headset sink's stream, writing to :class:`PageLink` with :data:`HEADER` in front
    of every access unit, and the page's reports turned into latency."""

    def __init__(
        self,
        link: PageLink,
        peer: tuple[str, int],
        source: str,
        camera_index: int,
        codec: str,
        fps: int,
        settings: WebXRVideoSettings,
        on_end: Any = None,
        totals: dict[str, LatencyHistogram] | None = None,
    ):
        request = P.CameraRequest(
            width=settings.width,
            height=settings.height,
            fps=fps,
            bitrate=settings.bitrate,
            port=peer[1],
            camera=source or "-",
            ip=peer[0],
        )
        super().__init__(request, source, settings.stream_settings(), 0, on_end=on_end)
        self.link, self.peer, self.codec = link, peer, codec
        self.camera_index = camera_index
        self.jpeg_quality = settings.jpeg_quality
        self.max_decoding = settings.max_decoding
        self.acked = -1  # the newest seq the page decoded (-1: it never said; no limit then)
        self.dropped_behind = 0  # skipped because the page had max_decoding frames still to decode
        self.same_clock = _is_loopback(peer[0])
        self._sent: collections.OrderedDict[int, tuple[int, int]] = collections.OrderedDict()
        self._sent_lock = threading.Lock()
        self._seq = 0
        self.page_stages = {k: LatencyHistogram() for k in ("deliver", "decode", "draw")}
        self.latency = {k: LatencyHistogram() for k in LATENCIES}
        self.totals = totals  # the sink's, over all its pages
        self.page_counts: collections.Counter[str] = collections.Counter()
        self.records: collections.deque[tuple[int, int, int, int]] = collections.deque(
            maxlen=max(1, settings.timing_records)
        )
        self.keep_records = settings.timing_records > 0
        self.pings: collections.deque[tuple[int, float]] = collections.deque(maxlen=PINGS_KEPT)

    def __repr__(self) -> str:
        r = self.request
        return f"page {self.peer[0]}:{self.peer[1]} ({self.source or 'first source'} {r.width}x{r.height}@{r.fps} {self.codec})"

    def offer(self, frame: VideoFrame | EncodedFrame) -> None:
        """As the headset stream's, but a frame the page could not decode in time is skipped here,
        before encoding (the stream stays valid), while ``max_decoding`` frames are still undecoded."""
        if self.max_decoding and self.acked >= 0 and self._seq - 1 - self.acked >= self.max_decoding:
            self.dropped_behind += 1
            return
        super().offer(frame)

    def decoded(self, seq: int) -> None:
        """The page decoded frame ``seq``."""
        self.acked = max(self.acked, seq)

    # --- the transport (HeadsetStream's steps) -------------------------------------------------
    def _connect(self) -> Any:
        return self.link  # the page connected to us

    def _queued(self, link: Any) -> int:
        return link.queued()

    def _convert(self, frame: VideoFrame) -> Any:
        if self.codec == "h264":
            return super()._convert(frame)
        img = frame.image
        r = self.request
        if img.shape[1] != r.width or img.shape[0] != r.height:
            img = cv2.resize(img, (r.width, r.height), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)

    def _encoder(self) -> Any:
        return super()._encoder() if self.codec == "h264" else JpegEncoder(self.jpeg_quality)

    def _send_unit(self, link: Any, unit: bytes, frame: VideoFrame | EncodedFrame, keyframe: bool) -> int:
        jpeg = self.codec == "jpeg"
        seq = self._seq
        self._seq += 1
        send_us = epoch_us()
        header = pack_header(
            seq,
            send_us,
            self.request.width,
            self.request.height,
            self.camera_index,
            keyframe=keyframe or jpeg,
            jpeg=jpeg,
            sbs=frame.layout == "sbs",
        )
        with self._sent_lock:
            self._sent[seq] = (frame.capture_ns, send_us)
            while len(self._sent) > REPORTS_KEPT:
                self._sent.popitem(last=False)
        link.send(header + unit)
        return len(header) + len(unit)

    def set_fps(self, fps: int) -> None:
        """The page asks for another rate: the cap follows (the sink passes it on to the source)."""
        self.request = dataclasses.replace(self.request, fps=fps)
        self._period_ns = int(1e9 / fps)

    # --- the page's side ------------------------------------------------------------------------
    def pong(self, sent_us: int, page_us: float, now_us: int) -> None:
        """A ping sent at ``sent_us`` came back at ``now_us`` with the page's clock ``page_us``."""
        rtt = now_us - sent_us
        if rtt >= 0 and math.isfinite(page_us):
            self.pings.append((rtt, page_us - (sent_us + now_us) / 2))

    def clock(self) -> tuple[float, float | None]:
        """(offset of the page's clock from ours in us, round trip of the best exchange or None)."""
        if not self.pings:
            return 0.0, None
        rtt, offset = min(self.pings)
        return (0.0 if self.same_clock else offset), rtt

    def report(self, frames: list[Any]) -> int:
        """The page's times of frames (``[seq, received, decoded, drawn]``, its clock in us; decoded or
        drawn null when it did not); the number used."""
        offset, _ = self.clock()
        mono_now, epoch_now = time.monotonic_ns(), epoch_us()
        used = 0
        for item in frames:
            parsed = _report_item(item)
            if parsed is None:
                self.page_counts["bad_report"] += 1
                continue
            seq, received, decoded, drawn = parsed
            with self._sent_lock:
                sent = self._sent.get(seq)
            if sent is None:
                self.page_counts["unknown_seq"] += 1
                continue
            capture_ns, send_us = sent
            used += 1
            self.page_counts["received"] += 1
            rx = received - offset
            self.page_stages["deliver"].add((rx - send_us) * 1e3)
            if decoded is None:
                self.page_counts["not_decoded"] += 1
                continue
            self.page_counts["decoded"] += 1
            dec = decoded - offset
            self.page_stages["decode"].add((dec - rx) * 1e3)
            self._latency("send_to_decoded", (dec - send_us) * 1e3)
            if drawn is None:
                self.page_counts["not_drawn"] += 1  # a newer frame was decoded before the next draw
                drawn_ns = None
            else:
                self.page_counts["drawn"] += 1
                drw = drawn - offset
                self.page_stages["draw"].add((drw - dec) * 1e3)
                self._latency("send_to_drawn", (drw - send_us) * 1e3)
                capture_epoch_us = epoch_now - (mono_now - capture_ns) / 1e3
                self._latency("capture_to_drawn", (drw - capture_epoch_us) * 1e3)
                drawn_ns = int((drw - send_us) * 1e3)
            if self.keep_records:
                self.records.append(
                    (seq, int((rx - send_us) * 1e3), int((dec - send_us) * 1e3), drawn_ns or -1)
                )
        return used

    def _latency(self, key: str, ns: float) -> None:
        self.latency[key].add(ns)
        if self.totals is not None:
            self.totals[key].add(ns)

    def health(self) -> dict[str, Any]:
        out = super().health()
        offset, rtt = self.clock()
        out.update(
            target=f"page {self.peer[0]}:{self.peer[1]}",
            codec=self.codec,
            dropped_behind=self.dropped_behind,
            page=dict(self.page_counts),
            clock={
                "same": self.same_clock,
                "offset_us": round(offset, 1),
                "rtt_us": None if rtt is None else round(rtt, 1),
            },
            latency_us={k: h.summary_us() for k, h in self.latency.items()},
        )
        out["stages_us"].update({k: h.summary_us() for k, h in self.page_stages.items()})
        return out


def _report_item(item: Any) -> tuple[int, float, float | None, float | None] | None:
    """``[seq, received, decoded|null, drawn|null]`` with finite numbers, or None."""
    if not isinstance(item, list) or len(item) != 4 or not isinstance(item[0], int):
        return None
    times = []
    for v in item[1:]:
        if v is None:
            times.append(None)
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            times.append(float(v))
        else:
            return None
    if times[0] is None:
        return None
    return item[0], times[0], times[1], times[2]


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return host == "localhost"


class WebXRVideoSink(StreamFanOut, VideoSink):
    """Streams the pipeline's video to every page connected to the WebXR server's ``/ws/video``
    (frames to the pages' streams, fps requests and ended records: :class:`StreamFanOut`)."""

    def __init__(self, settings: WebXRVideoSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.ctx = ctx or BuildContext()
        self.server: Any = None
        self._streams: tuple[PageStream, ...] = ()
        self._lock = threading.Lock()
        self.ended: collections.deque[dict] = collections.deque(maxlen=32)
        self.counters: collections.Counter[str] = collections.Counter()
        self.latency = {k: LatencyHistogram() for k in LATENCIES}

    # --- lifetime ------------------------------------------------------------------------------
    def connect(self) -> None:
        from xrtk.devices.webxr.server import WebXRServer

        hub = self.ctx.video
        if hub is not None and hub.sources:
            missing = [c for c in self.settings.cameras if c not in hub.sources]
            if missing:
                raise DeviceError(
                    f"webxr video sink: cameras {', '.join(missing)} are not video sources of this pipeline "
                    f"(it has: {', '.join(hub.sources)})"
                )
        self.server = WebXRServer.acquire(self._server_settings())
        self.server.add_socket(PATH, self._handle)
        log.info("webxr video sink: the page's video on port %d, %s", self.server.port, PATH)

    def _server_settings(self) -> Any:
        """The page server's settings: the pipeline's ``webxr`` XR source's (the sinks connect first,
        so the sink may be the one that starts it), else those of the one running in this process."""
        from xrtk.devices.webxr.server import WebXRServer, WebXRServerSettings

        xr = getattr(self.ctx.spec, "xr", None)
        if xr is not None and xr.type == "webxr":
            settings = xr.settings
            return settings if isinstance(settings, WebXRServerSettings) else settings.server
        running = WebXRServer.current()
        if running is None:
            raise DeviceError(
                "webxr video sink: no WebXR page server to stream to: use it with the XR source "
                "`xr: {type: webxr}` (whose bind, port and tls serve the page)"
            )
        return running.settings

    def close(self) -> None:
        with self._lock:
            streams = self._streams
        for st in streams:
            st.stop("sink closed", wait=False)
        for st in streams:
            st.stop("sink closed", wait=True)
        server, self.server = self.server, None
        if server is not None:
            server.release()

    def _cameras(self) -> list[str]:
        if self.settings.cameras:
            return list(self.settings.cameras)
        hub = self.ctx.video
        return list(hub.sources) if hub is not None and hub.sources else []

    # --- one page (on the server's asyncio loop) -------------------------------------------------
    async def _handle(self, conn: Any, page: Any = None) -> None:
        peer = _peer(conn)
        try:
            hello = await asyncio.wait_for(conn.recv(), self.settings.hello_timeout_s)
        except Exception:  # noqa: BLE001 - no hello (timeout, closed, ...): nothing was started
            self._reject(
                "no_hello",
                "page %s:%d sent no hello within %g s; closed",
                *peer,
                self.settings.hello_timeout_s,
            )
            return
        msg = self._message(hello, peer)
        if msg is None or msg.get("type") != "hello":
            self._reject("bad_hello", "page %s:%d: the first message was no hello; closed", *peer)
            return
        st = self._open(conn, peer, msg)
        if st is None:
            await conn.send(json.dumps({"type": "refused", "reason": "too many pages"}))
            return
        await conn.send(json.dumps(self._hello_reply(st)))
        pump = asyncio.ensure_future(st.link.pump())
        pinger = asyncio.ensure_future(self._ping(conn, st))
        try:
            async for raw in conn:
                msg = self._message(raw, peer)
                if msg is not None:
                    self._act(st, msg, peer)
        except Exception:  # noqa: BLE001 - the page went away
            pass
        finally:
            pinger.cancel()
            st.link.close()
            pump.cancel()
            st.stop("the page closed", wait=False)

    def _hello_reply(self, st: PageStream) -> dict[str, Any]:
        return {
            "type": "hello",
            "codec": st.codec,
            "codec_string": CODEC_STRING,
            "width": st.request.width,
            "height": st.request.height,
            "fps": st.request.fps,
            "cameras": self._cameras(),
            "camera": st.camera_index,
        }

    def _open(self, conn: Any, peer: tuple[str, int], msg: dict[str, Any]) -> PageStream | None:
        s = self.settings
        codec = msg.get("codec") if msg.get("codec") in CODECS else "h264"
        fps = _int_in(msg.get("fps"), 1, s.fps) or s.fps
        cameras = self._cameras()
        source = msg.get("camera") if msg.get("camera") in cameras else (cameras[0] if cameras else "")
        index = cameras.index(source) if source in cameras else 0
        loop = asyncio.get_running_loop()
        with self._lock:
            live = [st for st in self._streams if st.alive]
            if len(live) >= s.max_pages:
                self._reject(
                    "refused_full", "page %s:%d refused: already %d pages (max_pages)", *peer, len(live)
                )
                return None
            st = PageStream(
                PageLink(conn, loop),
                peer,
                source,
                index,
                codec,
                fps,
                s,
                on_end=self._ended,
                totals=self.latency,
            )
            self._streams = (*live, st)
            st.start()
        self.counters["pages"] += 1
        self._ask_rate(st)
        log.info("webxr video sink: %s joined", st)
        return st

    def _act(self, st: PageStream, msg: dict[str, Any], peer: tuple[str, int]) -> None:
        kind = msg.get("type")
        if kind == "report" and isinstance(msg.get("frames"), list):
            st.report(msg["frames"])
        elif (
            kind == "pong" and isinstance(msg.get("sent"), int) and isinstance(msg.get("page"), (int, float))
        ):
            st.pong(msg["sent"], float(msg["page"]), epoch_us())
        elif kind == "decoded" and _int_in(msg.get("seq"), 0, 2**32 - 1) is not None:
            st.decoded(msg["seq"])
        elif kind == "keyframe":
            self.counters["keyframe_requests"] += 1
            st.request_keyframe()
        elif kind == "fps" and _int_in(msg.get("fps"), 1, self.settings.fps):
            st.set_fps(int(msg["fps"]))
            self._ask_rate(st)
        else:
            self._reject("bad_message", "page %s:%d: message %.60r ignored", *peer, kind)

    async def _ping(self, conn: Any, st: PageStream) -> None:
        with contextlib.suppress(Exception):
            while True:
                await conn.send(json.dumps({"type": "ping", "sent": epoch_us()}))
                await asyncio.sleep(PING_INTERVAL_S)

    def _message(self, raw: Any, peer: tuple[str, int]) -> dict[str, Any] | None:
        """A text message as a JSON object, or None (counted and logged: binary, oversized, not JSON)."""
        if not isinstance(raw, str):
            self._reject("bad_message", "page %s:%d sent a binary message; ignored", *peer)
            return None
        if len(raw) > MAX_TEXT_BYTES:
            self._reject("bad_message", "page %s:%d sent %d bytes in one message; ignored", *peer, len(raw))
            return None
        try:
            msg = json.loads(raw)
        except ValueError:
            self._reject("bad_message", "page %s:%d sent a message that is not JSON; ignored", *peer)
            return None
        if not isinstance(msg, dict):
            self._reject("bad_message", "page %s:%d sent JSON that is no object; ignored", *peer)
            return None
        return msg

    def _reject(self, counter: str, message: str, *args: Any) -> None:
        """Log a bad input, then count it (a counter that moved means its line is out)."""
        log.warning("webxr video sink: " + message, *args)
        self.counters[counter] += 1

    def health(self) -> dict[str, Any]:
        return {
            "path": PATH,
            "streams": [st.health() for st in self._streams],
            "ended": list(self.ended)[-4:],
            "counters": dict(self.counters),
            "latency_us": {k: h.summary_us() for k, h in self.latency.items()},
        }


def _int_in(v: Any, lo: int, hi: int) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi else None


def _peer(conn: Any) -> tuple[str, int]:
    addr = getattr(conn, "remote_address", None) or ("?", 0)
    return str(addr[0]), int(addr[1])


@hookimpl
def xrtk_video_sinks() -> list[Plugin]:
    return [
        Plugin(
            "webxr",
            WebXRVideoSink,
            WebXRVideoSettings,
            "the WebXR page (xr type webxr): H.264 over its /ws/video WebSocket, decoded with WebCodecs, drawn per eye",
        )
    ]
