"""Video sink ``headset``: the sender side of the XRoboToolkit video protocol (spec section 5).

A control server listens on TCP 13579 (``bind``/``port``). A headset connects, sends ``OPEN_CAMERA``
with a CameraRequest naming a camera ("ZED", "VR"), a size, fps, bitrate and the ip:port where its
decoder listens; this sink connects back there and streams H.264 Annex-B, one access unit per
4-byte big-endian length-prefixed chunk. Every headset gets its own :class:`HeadsetStream` (its own
thread and encoder at the size and bitrate it asked for). A new request from the same control
connection, or for the same ip:port, restarts the stream; ``CLOSE_CAMERA`` stops it. The fps a
headset asks for is passed on to its source (:meth:`xrtk.video.VideoHub.request_fps`: a render
runs at the highest rate its headsets ask, within its ``max_fps``) while its stream lives.

Pre-encoded input: a source that delivers H.264 already encoded (:class:`xrtk.video.EncodedFrame`,
e.g. the ``remote`` video source: a camera on the robot PC, encoded once there) reaches
:meth:`HeadsetSink.put_encoded`; its access units are forwarded to the headset byte for byte, never
decoded or re-encoded (no encoder is made for such a stream). An access unit can only be decoded
after the one before it, so after any loss (a gap in ``seq``: dropped upstream, replaced in the slot,
skipped for backlog) and at the start of a stream nothing is sent until the next keyframe (IDR with
SPS/PPS), which the stream asks the source for (``request_keyframe``); counted in
``waiting_keyframe``. The fps cap does not apply to it (skipping would break the stream): the
sender near the camera sets the rate, size and bitrate, and a size other than the headset asked
for is logged once.

Never blocking, bounded memory: ``put`` only replaces the one pending frame of each stream (a
stream that is still encoding skips frames, the H.264 stream stays valid because frames are dropped
before encoding). A receiver that reads slowly makes the socket queue grow: above
``max_queued_bytes`` frames are skipped; one that reads nothing for ``stall_timeout_s`` is dropped
with a log line. Bad control input (framing, magic, version, unknown commands, cameras this PC does
not have) is logged and ignored; framing errors close only that control connection.
"""

from __future__ import annotations

import collections
import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

from xrtk.devices.video import protocol as P
from xrtk.devices.video.codec import EncoderConfig, H264Encoder, nal_types, rgb_to_i420
from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, VideoFrame, VideoSink
from xrtk.settings import setting
from xrtk.stats import LatencyHistogram
from xrtk.video import EncodedFrame

log = logging.getLogger("xrtk.video.headset")

try:  # Linux: bytes still queued in a socket's send buffer
    import fcntl
    import termios

    _TIOCOUTQ: int | None = termios.TIOCOUTQ
except (ImportError, AttributeError):  # pragma: no cover - not Linux
    _TIOCOUTQ = None


def socket_queued_bytes(sock: socket.socket) -> int:
    """Bytes written to ``sock`` that the peer has not acknowledged yet (0 where unsupported)."""
    if _TIOCOUTQ is None:
        return 0
    try:
        buf = fcntl.ioctl(sock.fileno(), _TIOCOUTQ, b"\0\0\0\0")
        return struct.unpack("i", buf)[0]
    except OSError:
        return 0


@dataclass
class HeadsetSinkSettings:
    """The headset sender. Ports are TCP ports, times in seconds, bitrates in bit/s."""

    bind: str = setting(
        "0.0.0.0",
        "address of the 13579 control server (0.0.0.0: every interface, what the headset app needs; "
        "127.0.0.1 for loopback only)",
    )
    port: int = setting(P.CONTROL_PORT, "control port (0: any free port)", min=0, max=65535)
    cameras: dict[str, str] = setting(
        doc="camera names a headset may request -> the xrtk video source streamed for it "
        "('' = the first source this sink receives); other names are refused",
        factory=lambda: {"ZED": "", "VR": ""},
    )
    idr_interval: int = setting(60, "frames between IDR frames (SPS/PPS repeat there)", min=1, max=3600)
    bitrate: int = setting(0, "bit/s to encode at (0: the bitrate the headset requests)", min=0)
    limit_fps: bool = setting(True, "skip frames to stay at the fps the headset requests")
    encoder_threads: int = setting(1, "x264 sliced threads per stream", min=1, max=8)
    qp_max: int = setting(
        45,
        "highest quantiser: stops x264 from skipping whole frames after an IDR at low bitrates",
        min=10,
        max=51,
    )
    max_streams: int = setting(4, "headsets served at once", min=1, max=64)
    max_connections: int = setting(16, "control connections at once", min=1)
    connect_timeout_s: float = setting(5.0, "connecting back to the headset", min=0.05)
    stall_timeout_s: float = setting(3.0, "drop a headset that accepts no byte for this long", min=0.05)
    max_queued_bytes: int = setting(
        0,
        "skip frames while more than this is queued in the socket (0: 100 ms of bitrate, at least 64 kB)",
        min=0,
    )
    send_buffer_bytes: int = setting(0, "SO_SNDBUF of video sockets (0: OS default)", min=0)
    timing_records: int = setting(
        0, "keep per-frame stage timings of the last N frames per stream (for xrtk video test)", min=0
    )

    def __post_init__(self) -> None:
        for cam in self.cameras:
            if not cam or len(cam.encode("utf-8")) > 255:
                raise ValueError(
                    f"cameras: {cam!r} is not a camera name a CameraRequest can carry (1..255 bytes)"
                )


@dataclass(slots=True)
class FrameTiming:
    """Sender-side stage timestamps of one frame (monotonic ns)."""

    seq: int
    capture_ns: int
    offered_ns: int
    taken_ns: int
    converted_ns: int
    encoded_ns: int
    sent_ns: int
    nbytes: int


class HeadsetStream:
    """One headset: connect back to ``request.ip:port`` and stream H.264 until stopped or dropped."""

    def __init__(
        self,
        request: P.CameraRequest,
        source: str,
        settings: HeadsetSinkSettings,
        conn_id: int,
        on_end: Any = None,
    ):
        self.request = request
        self.source = source
        self.settings = settings
        self.conn_id = conn_id
        self.target = (request.ip, request.port)
        self._on_end = on_end
        self._cv = threading.Condition()
        self._pending: tuple[VideoFrame | EncodedFrame, int] | None = None
        self._next_au: int | None = None  # seq of the access unit that may follow (None: a keyframe)
        self._keyframe_wanted = False
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._last_accept_ns = 0
        self._allowance = 1.0
        self._period_ns = int(1e9 / request.fps) if settings.limit_fps else 0
        br = settings.bitrate or request.bitrate
        self.bitrate = br
        self.max_queued = settings.max_queued_bytes or max(65536, br // 80)
        self.frames_in = 0
        self.frames_sent = 0
        self.dropped_busy = 0  # replaced in the slot while the encoder was busy
        self.dropped_backlog = 0  # skipped because the socket queue was full
        self.skipped_rate = 0  # skipped to honour the requested fps
        self.waiting_keyframe = 0  # encoded access units not forwarded: no keyframe since a loss
        self.bytes_sent = 0
        self.queued_max = 0
        self.state = "starting"
        self.end_reason = ""
        self.stages = {k: LatencyHistogram() for k in ("capture", "queue", "convert", "encode", "send")}
        self.timings: collections.deque[FrameTiming] = collections.deque(
            maxlen=max(1, settings.timing_records)
        )
        self._thread = threading.Thread(
            target=self._run, name=f"xrtk-headset-{request.ip}:{request.port}", daemon=True
        )

    def __repr__(self) -> str:
        r = self.request
        return f"stream to {r.ip}:{r.port} ({r.camera} {r.width}x{r.height}@{r.fps} {self.bitrate // 1000} kbit/s)"

    def start(self) -> None:
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def offer(self, frame: VideoFrame | EncodedFrame) -> None:
        """Hand over a frame (or an access unit to forward); never blocks (replaces the pending one)."""
        if self._period_ns and not isinstance(frame, EncodedFrame):
            # frame-rate cap: a leaky bucket that lets jitter through but halves a 2x-too-fast source
            if self._last_accept_ns:
                gap = frame.capture_ns - self._last_accept_ns
                self._allowance = min(1.5, self._allowance + gap / self._period_ns)
            self._last_accept_ns = frame.capture_ns
            if self._allowance < 0.5:
                self.skipped_rate += 1
                return
            self._allowance -= 1.0
        with self._cv:
            if self._pending is not None:
                self.dropped_busy += 1
            self._pending = (frame, time.monotonic_ns())
            self.frames_in += 1
            self._cv.notify()

    def stop(self, reason: str = "stopped", wait: bool = True) -> None:
        if not self._stop.is_set():
            self.end_reason = self.end_reason or reason
            self._stop.set()
        with self._cv:
            self._cv.notify_all()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if wait and self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=self.settings.connect_timeout_s + 2.0)

    def _take(self) -> tuple[VideoFrame | EncodedFrame, int] | None:
        with self._cv:
            while self._pending is None and not self._stop.is_set():
                self._cv.wait(0.5)
            item, self._pending = self._pending, None
            return item

    def _connect(self) -> Any:
        """Connect back to the headset: the transport ``_stream`` writes to, or None (``end_reason``
        says why). Another transport (a WebSocket to a page: ``xrtk.devices.webxr.video``) overrides
        this with :meth:`_queued` and :meth:`_send_unit`; the transport needs ``shutdown`` and ``close``."""
        r = self.request
        s = self.settings
        try:
            sock = socket.create_connection(self.target, timeout=s.connect_timeout_s)
        except OSError as exc:
            self.end_reason = f"cannot connect to the headset at {r.ip}:{r.port}: {exc}"
            log.warning("%s: %s", self, self.end_reason)
            return None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if s.send_buffer_bytes:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, s.send_buffer_bytes)
        sock.settimeout(s.stall_timeout_s)
        return sock

    def _queued(self, sock: Any) -> int:
        """Bytes written to the transport that the receiver has not taken yet."""
        return socket_queued_bytes(sock)

    def _send_unit(self, sock: Any, unit: bytes, frame: VideoFrame | EncodedFrame, keyframe: bool) -> int:
        """Send one access unit (``keyframe``: an IDR, SPS/PPS in band) as one length-prefixed chunk;
        the bytes written."""
        self._send(sock, P.chunk_header(len(unit)) + unit)
        return len(unit) + 4

    def _convert(self, frame: VideoFrame) -> Any:
        """The picture the encoder takes: I420 at the requested size."""
        return rgb_to_i420(frame.image, self.request.width, self.request.height)

    def request_keyframe(self) -> None:
        """Make the next encoded frame a keyframe (a receiver joined or lost its decoder state); never blocks."""
        self._keyframe_wanted = True

    def _run(self) -> None:
        try:
            sock = self._connect()
            if sock is None:
                return
            self._sock = sock
            if self._stop.is_set():
                return
            self.state = "streaming"
            log.info("%s: streaming", self)
            self._stream(sock)
        except StreamStopped:
            pass
        except Exception as exc:  # noqa: BLE001 - a stream failing must not take the sink down
            self.end_reason = self.end_reason or f"{type(exc).__name__}: {exc}"
            log.error("%s failed: %s", self, self.end_reason)
        finally:
            self.state = "ended"
            sock = self._sock
            self._sock = None
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass
            if self.frames_sent or self.end_reason:
                log.info(
                    "%s ended after %d frames (%d skipped busy, %d skipped backlog): %s",
                    self,
                    self.frames_sent,
                    self.dropped_busy,
                    self.dropped_backlog,
                    self.end_reason or "stopped",
                )
            if self._on_end is not None:
                self._on_end(self)

    def _encoder(self) -> Any:
        """The encoder of a stream fed images (made at its first image: forwarded streams have none):
        ``encode(converted, capture_ns)`` -> access units, ``request_idr()``."""
        r, s = self.request, self.settings
        return H264Encoder(
            EncoderConfig(
                r.width,
                r.height,
                r.fps,
                self.bitrate,
                s.idr_interval,
                threads=s.encoder_threads,
                qp_max=s.qp_max,
            )
        )

    def _stream(self, sock: Any) -> None:
        keep = self.settings.timing_records > 0
        backlog_since = 0
        encoder: H264Encoder | None = None
        while not self._stop.is_set():
            item = self._take()
            if item is None:
                continue
            frame, offered = item
            taken = time.monotonic_ns()
            queued = self._queued(sock)
            self.queued_max = max(self.queued_max, queued)
            if self.frames_sent and queued > self.max_queued:
                self.dropped_backlog += 1
                self._next_au = None  # a skipped access unit: only a keyframe may follow
                backlog_since = backlog_since or taken
                if taken - backlog_since > self.settings.stall_timeout_s * 1e9:
                    self.end_reason = (
                        f"the headset read nothing for {self.settings.stall_timeout_s:g} s "
                        f"({queued} bytes stuck in the socket; it stopped reading or vanished); "
                        f"closing the stream"
                    )
                    return
                continue
            backlog_since = 0
            if isinstance(frame, EncodedFrame):
                self._forward(sock, frame, offered, taken)
                continue
            if encoder is None:
                encoder = self._encoder()
            if self._keyframe_wanted:
                self._keyframe_wanted = False
                encoder.request_idr()
            picture = self._convert(frame)
            converted = time.monotonic_ns()
            units = encoder.encode(picture, frame.capture_ns)
            encoded = time.monotonic_ns()
            nbytes = 0
            for au in units:
                nbytes += self._send_unit(sock, au, frame, 5 in nal_types(au[:4096]))
            sent = time.monotonic_ns()
            self.frames_sent += 1
            self.bytes_sent += nbytes
            st = self.stages
            st["capture"].add(offered - frame.capture_ns)
            st["queue"].add(taken - offered)
            st["convert"].add(converted - taken)
            st["encode"].add(encoded - converted)
            st["send"].add(sent - encoded)
            if keep:
                self.timings.append(
                    FrameTiming(frame.seq, frame.capture_ns, offered, taken, converted, encoded, sent, nbytes)
                )

    def _forward(self, sock: Any, frame: EncodedFrame, offered: int, taken: int) -> None:
        """Send one access unit as it is, if the headset's decoder can use it (see the module docstring)."""
        if not frame.keyframe and frame.seq != self._next_au:
            self._next_au = None
            self.waiting_keyframe += 1
            if frame.request_keyframe is not None:
                frame.request_keyframe()
            return
        if not self.frames_sent and (frame.width, frame.height) != (self.request.width, self.request.height):
            log.warning(
                "%s: forwarding %s's %dx%d stream as it is (the headset asked for %dx%d; set the size "
                "where it is encoded)",
                self,
                frame.camera,
                frame.width,
                frame.height,
                self.request.width,
                self.request.height,
            )
        au = frame.access_unit
        nbytes = self._send_unit(sock, au, frame, frame.keyframe)
        sent = time.monotonic_ns()
        self._next_au = frame.seq + 1
        self.frames_sent += 1
        self.bytes_sent += nbytes
        st = self.stages
        st["capture"].add(offered - frame.capture_ns)
        st["queue"].add(taken - offered)
        st["send"].add(sent - taken)
        if self.settings.timing_records > 0:
            self.timings.append(
                FrameTiming(frame.seq, frame.capture_ns, offered, taken, taken, taken, sent, nbytes)
            )

    def _send(self, sock: Any, data: bytes) -> None:
        """Send all of ``data``; give up when no byte is accepted for ``stall_timeout_s``."""
        view = memoryview(data)
        while view:
            if self._stop.is_set():
                raise StreamStopped()
            try:
                n = sock.send(view)
            except TimeoutError:
                self.end_reason = (
                    f"the headset read nothing for {self.settings.stall_timeout_s:g} s "
                    f"(it stopped reading or vanished); closing the stream"
                )
                raise StreamStopped() from None
            except OSError as exc:
                if not self._stop.is_set():
                    self.end_reason = f"the headset closed the video connection ({exc})"
                raise StreamStopped() from None
            view = view[n:]

    def health(self) -> dict[str, Any]:
        return {
            "target": f"{self.request.ip}:{self.request.port}",
            "camera": self.request.camera,
            "source": self.source,
            "size": f"{self.request.width}x{self.request.height}",
            "fps": self.request.fps,
            "bitrate": self.bitrate,
            "state": self.state,
            "frames_in": self.frames_in,
            "frames_sent": self.frames_sent,
            "dropped_busy": self.dropped_busy,
            "dropped_backlog": self.dropped_backlog,
            "skipped_rate": self.skipped_rate,
            "waiting_keyframe": self.waiting_keyframe,
            "bytes_sent": self.bytes_sent,
            "queued_max": self.queued_max,
            "end_reason": self.end_reason,
            "stages_us": {k: h.summary_us() for k, h in self.stages.items()},
        }


class StreamStopped(Exception):
    """Leave a stream's loop (the reason is in ``end_reason``); raised by a transport's send."""


class StreamFanOut:
    """What a sink of :class:`HeadsetStream` s does with them (the ``headset`` sink, the ``webxr``
    sink): frames to the streams of their camera, each stream's fps asked of its source while it
    lives, and its final record in ``ended`` as it leaves ``streams``. The sink sets ``ctx``,
    ``_lock``, ``_streams`` (a tuple, replaced whole) and ``ended``."""

    ctx: BuildContext
    _lock: threading.Lock
    _streams: tuple[HeadsetStream, ...]
    ended: collections.deque[dict]

    def put(self, frame: VideoFrame | EncodedFrame) -> None:
        for st in self._streams:
            if not st.source:
                st.source = frame.camera
                self._ask_rate(st)
            if st.source == frame.camera:
                st.offer(frame)

    def _ask_rate(self, st: HeadsetStream, withdraw: bool = False) -> None:
        """Ask ``st``'s source for the fps its receiver requested (or withdraw the request)."""
        hub = self.ctx.video
        if hub is None or not st.source:
            return
        hub.request_fps(st.source, st, None if withdraw else float(st.request.fps))
        if not withdraw and st.state == "ended":  # it ended meanwhile: its own withdrawal may have come first
            hub.request_fps(st.source, st, None)

    @property
    def streams(self) -> tuple[HeadsetStream, ...]:
        return self._streams

    def _ended(self, st: HeadsetStream) -> None:
        """A stream's last act: its record enters ``ended`` as it leaves ``streams`` (one step under the lock)."""
        self._ask_rate(st, withdraw=True)
        record = st.health()
        with self._lock:
            self.ended.append(record)
            self._streams = tuple(x for x in self._streams if x is not st)


class HeadsetSink(StreamFanOut, VideoSink):
    """Serves XRoboToolkit headsets: the 13579 control server plus one :class:`HeadsetStream` per headset."""

    def __init__(self, settings: HeadsetSinkSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.ctx = ctx or BuildContext()
        self._server: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._conns: dict[int, socket.socket] = {}
        self._conn_threads: list[threading.Thread] = []
        self._streams: tuple[HeadsetStream, ...] = ()
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._next_conn = 0
        self.ended: collections.deque[dict] = collections.deque(maxlen=32)
        self.counters = collections.Counter()
        self.port = settings.port

    # --- lifetime ------------------------------------------------------------------------------
    def connect(self) -> None:
        s = self.settings
        self._closing.clear()
        try:
            srv = socket.create_server((s.bind, s.port), reuse_port=False)
        except OSError as exc:
            raise DeviceError(f"headset sink: cannot listen on {s.bind}:{s.port}: {exc}") from None
        srv.settimeout(0.5)
        self._server = srv
        self.port = srv.getsockname()[1]
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name="xrtk-headset-control", daemon=True
        )
        self._accept_thread.start()
        hub = self.ctx.video
        if hub is not None and hub.sources:
            for cam, src in s.cameras.items():
                if src and src not in hub.sources:
                    log.warning(
                        "headset sink: camera %r maps to video source %r, which this pipeline does not "
                        "have (it has: %s); requests for it will be refused",
                        cam,
                        src,
                        ", ".join(hub.sources),
                    )
        log.info(
            "headset sink: control server on %s:%d (cameras: %s)", s.bind, self.port, ", ".join(s.cameras)
        )

    def close(self) -> None:
        self._closing.set()
        srv, self._server = self._server, None
        if srv is not None:
            try:
                srv.shutdown(socket.SHUT_RDWR)  # wakes the accept() of the control thread on Linux
            except OSError:
                pass
            srv.close()
        with self._lock:
            conns = list(self._conns.values())
            streams = self._streams  # each leaves ``streams`` when it has ended (``_ended``)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for st in streams:
            st.stop("sink closed", wait=False)
        for st in streams:
            st.stop("sink closed", wait=True)
        if self._accept_thread is not None:
            self._accept_thread.join(timeout=2.0)
            self._accept_thread = None
        for t in self._conn_threads:
            t.join(timeout=2.0)
        self._conn_threads.clear()

    # --- frames --------------------------------------------------------------------------------
    def put_encoded(self, frame: EncodedFrame) -> None:
        """Forward an access unit encoded elsewhere to its camera's streams, as it is (never blocks)."""
        self.put(frame)

    # --- control channel -----------------------------------------------------------------------
    def _accept_loop(self) -> None:
        srv = self._server
        while not self._closing.is_set() and srv is not None:
            try:
                conn, addr = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            with self._lock:
                self._conn_threads = [t for t in self._conn_threads if t.is_alive()]
                if len(self._conns) >= self.settings.max_connections:
                    log.warning(
                        "headset sink: refusing control connection from %s:%d (already %d open)",
                        addr[0],
                        addr[1],
                        len(self._conns),
                    )
                    conn.close()
                    continue
                self._next_conn += 1
                cid = self._next_conn
                self._conns[cid] = conn
                t = threading.Thread(
                    target=self._serve, args=(cid, conn, addr), name=f"xrtk-headset-ctl{cid}", daemon=True
                )
                self._conn_threads.append(t)
            t.start()

    def _serve(self, cid: int, conn: socket.socket, addr: tuple) -> None:
        peer = f"{addr[0]}:{addr[1]}"
        log.info("headset sink: control connection from %s", peer)
        conn.settimeout(None)
        try:
            while not self._closing.is_set():
                try:
                    body = P.read_body(conn)
                except P.ConnectionClosed as exc:
                    if exc.partial:
                        log.warning("headset sink: %s closed the control connection mid-message", peer)
                    break
                except P.ProtocolError as exc:
                    self._reject(
                        "bad_framing", "bad control message from %s: %s; closing that connection", peer, exc
                    )
                    break
                except OSError:
                    break
                try:
                    command, data = P.decode_body(body)
                except P.ProtocolError as exc:  # the outer framing held: keep the connection
                    self._reject("bad_message", "malformed control message from %s ignored: %s", peer, exc)
                    continue
                self.handle_command(cid, peer, command, data)
        finally:
            with self._lock:
                self._conns.pop(cid, None)
            try:
                conn.close()
            except OSError:
                pass
            log.info("headset sink: control connection from %s closed", peer)

    def handle_command(self, cid: int, peer: str, command: str, data: bytes) -> None:
        """Act on one decoded control message (public for tests and other transports)."""
        if command == P.OPEN_CAMERA:
            try:
                req = P.CameraRequest.unpack(data)
            except P.ProtocolError as exc:
                self._reject("bad_request", "OPEN_CAMERA from %s ignored: %s", peer, exc)
                return
            self._open(cid, peer, req)
        elif command == P.CLOSE_CAMERA:
            if data:
                log.warning(
                    "headset sink: CLOSE_CAMERA from %s carries %d data bytes (ignored)", peer, len(data)
                )
            self.counters["close"] += 1
            n = self._stop_where(lambda st: st.conn_id == cid, "CLOSE_CAMERA")
            log.info("headset sink: CLOSE_CAMERA from %s: %d stream(s) stopped", peer, n)
        else:
            self._reject(
                "unknown_command",
                "unknown command %r from %s ignored (known: %s)",
                command[:64],
                peer,
                ", ".join(P.COMMANDS),
            )

    def _open(self, cid: int, peer: str, req: P.CameraRequest) -> None:
        s = self.settings
        if req.camera not in s.cameras:
            self._reject(
                "unknown_camera",
                "%s asked for camera %r, which this PC does not have (it offers: %s); ignored",
                peer,
                req.camera,
                ", ".join(s.cameras),
            )
            return
        source = s.cameras[req.camera]
        hub = self.ctx.video
        if source and hub is not None and hub.sources and source not in hub.sources:
            self._reject(
                "unknown_camera",
                "%s asked for camera %r -> video source %r, which is not running (running: %s); ignored",
                peer,
                req.camera,
                source,
                ", ".join(hub.sources),
            )
            return
        problems = req.problems()
        if problems:
            self._reject("bad_request", "OPEN_CAMERA from %s ignored: unusable %s", peer, "; ".join(problems))
            return
        if req.enable_mv_hevc:
            log.warning(
                "headset sink: %s asked for MV-HEVC; the headset decodes H.264 only, sending H.264", peer
            )
        self.counters["open"] += 1
        replaced = self._stop_where(
            lambda st: st.conn_id == cid or st.target == (req.ip, req.port), "replaced by a new OPEN_CAMERA"
        )
        with self._lock:
            if self._closing.is_set():
                return
            live = [st for st in self._streams if st.alive]
            if len(live) >= s.max_streams:
                self._reject(
                    "refused_full",
                    "OPEN_CAMERA from %s refused: already %d streams (max_streams)",
                    peer,
                    len(live),
                )
                return
            st = HeadsetStream(req, source, s, cid, on_end=self._ended)
            self._streams = (*live, st)
            st.start()  # under the lock: close() never sees a stream that is listed but not started
        self._ask_rate(st)  # a source named in cameras:; '' is known at its first frame (put)
        log.info("headset sink: OPEN_CAMERA from %s -> %s%s", peer, st, " (restarted)" if replaced else "")

    def _reject(self, counter: str, message: str, *args: Any) -> None:
        """Log a bad input, then count it: whoever sees the counter move finds the line already logged."""
        log.warning("headset sink: " + message, *args)
        self.counters[counter] += 1

    def _stop_where(self, pred: Any, reason: str) -> int:
        """Stop (and wait for) the matching streams; each leaves ``streams`` itself, in :meth:`_ended`."""
        with self._lock:
            old = [st for st in self._streams if pred(st)]
        for st in old:
            st.stop(reason)
        return len(old)

    def health(self) -> dict[str, Any]:
        return {
            "port": self.port,
            "control_connections": len(self._conns),
            "streams": [st.health() for st in self._streams],
            "ended": list(self.ended)[-4:],
            "counters": dict(self.counters),
        }


@hookimpl
def xrtk_video_sinks() -> list[Plugin]:
    return [
        Plugin(
            "headset",
            HeadsetSink,
            HeadsetSinkSettings,
            "XRoboToolkit headset: control server on TCP 13579, H.264 to the ip:port each headset asks for",
        )
    ]
