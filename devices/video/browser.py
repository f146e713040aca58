"""Video sink ``browser``: MJPEG over HTTP for operators without a headset (standard library only).

``http://HOST:PORT/`` shows every source the sink receives; ``/stream/<source>.mjpg`` is a
``multipart/x-mixed-replace`` JPEG stream, ``/snapshot/<source>.jpg`` one picture. JPEG encoding
happens on one sink thread, only while someone watches, at most ``max_fps``; each client is sent
the newest picture when it is ready for one, so a slow browser skips frames instead of queueing
them. Binds 127.0.0.1 by default: set ``bind: 0.0.0.0`` to watch from another machine (there is
no authentication).
"""

from __future__ import annotations

import html
import logging
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import unquote

import cv2

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, VideoFrame, VideoSink
from xrtk.settings import setting

log = logging.getLogger("xrtk.video.browser")
BOUNDARY = "xrtkframe"


@dataclass
class BrowserSinkSettings:
    """MJPEG over HTTP. Sizes in pixels, rates in Hz."""

    bind: str = setting("127.0.0.1", "HTTP address (0.0.0.0 to allow other machines)")
    port: int = setting(8080, "HTTP port (0: any free port)", min=0, max=65535)
    quality: int = setting(80, "JPEG quality", min=1, max=100)
    max_fps: float = setting(30.0, "JPEG frames per second per source at most", min=0.5)
    max_width: int = setting(1280, "downscale wider frames to this width (0: never)", min=0)
    max_clients: int = setting(8, "viewers at once", min=1)


class _Latest:
    """The newest JPEG of one source, with a condition to wait for the next one."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.jpeg = b""
        self.seq = 0
        self.raw: VideoFrame | None = None


class BrowserSink(VideoSink):
    """Serves the newest frame of each source as MJPEG; encodes only while a client watches."""

    def __init__(self, settings: BrowserSinkSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self._server: ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []
        self._latest: dict[str, _Latest] = {}
        self._lock = threading.Lock()
        self._pending = threading.Condition()
        self._stop = threading.Event()
        self.clients = 0
        self.encoded = 0
        self.port = settings.port

    def connect(self) -> None:
        s = self.settings
        sink = self

        class Handler(_Handler):
            owner = sink

        try:
            self._server = ThreadingHTTPServer((s.bind, s.port), Handler)
        except OSError as exc:
            raise DeviceError(f"browser sink: cannot listen on {s.bind}:{s.port}: {exc}") from None
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._stop.clear()
        for target, name in (
            (self._server.serve_forever, "xrtk-browser-http"),
            (self._encode_loop, "xrtk-browser-jpeg"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info(
            "browser sink: watch at http://%s:%d/", s.bind if s.bind != "0.0.0.0" else "localhost", self.port
        )

    def close(self) -> None:
        self._stop.set()
        with self._pending:
            self._pending.notify_all()
        with self._lock:
            slots = list(self._latest.values())
        for slot in slots:
            with slot.cv:
                slot.cv.notify_all()
        srv, self._server = self._server, None
        if srv is not None:
            srv.shutdown()
            srv.server_close()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def _slot(self, name: str) -> _Latest:
        with self._lock:
            slot = self._latest.get(name)
            if slot is None:
                slot = self._latest[name] = _Latest()
            return slot

    def put(self, frame: VideoFrame) -> None:
        if self.clients <= 0:
            self._slot(frame.camera).raw = frame  # keep the newest for a snapshot; no encoding
            return
        self._slot(frame.camera).raw = frame
        with self._pending:
            self._pending.notify()

    def _encode_loop(self) -> None:
        period = 1.0 / self.settings.max_fps
        last: dict[
            str, VideoFrame
        ] = {}  # the frame last encoded per source (not its id(): addresses are reused)
        next_at: dict[str, float] = {}
        while not self._stop.is_set():
            with self._pending:
                self._pending.wait(0.2)
            if self.clients <= 0:
                continue
            with self._lock:
                items = list(self._latest.items())
            for name, slot in items:
                frame = slot.raw
                now = time.monotonic()
                if frame is None or last.get(name) is frame or now < next_at.get(name, 0.0):
                    continue
                last[name] = frame
                next_at[name] = now + period * 0.9
                self._publish(slot, self._jpeg(frame))

    def _jpeg(self, frame: VideoFrame) -> bytes:
        img = frame.image
        mw = self.settings.max_width
        if mw and img.shape[1] > mw:
            img = cv2.resize(
                img, (mw, max(2, int(img.shape[0] * mw / img.shape[1]))), interpolation=cv2.INTER_AREA
            )
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.settings.quality]
        )
        self.encoded += 1
        return buf.tobytes() if ok else b""

    def _publish(self, slot: _Latest, jpeg: bytes) -> None:
        with slot.cv:
            slot.jpeg = jpeg
            slot.seq += 1
            slot.cv.notify_all()

    def snapshot(self, name: str) -> bytes:
        slot = self._slot(name)
        if slot.raw is None:
            return b""
        return self._jpeg(slot.raw)

    def source_names(self) -> list[str]:
        with self._lock:
            return sorted(self._latest)

    def health(self) -> dict[str, Any]:
        return {
            "port": self.port,
            "clients": self.clients,
            "encoded": self.encoded,
            "sources": self.source_names(),
        }


class _Handler(BaseHTTPRequestHandler):
    owner: BrowserSink
    server_version = "xrtk-mjpeg"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("browser sink: %s " + format, self.address_string(), *args)

    def do_GET(self) -> None:
        sink = self.owner
        path = unquote(self.path.split("?", 1)[0])
        if path in ("/", "/index.html"):
            names = sink.source_names()
            body = (
                "".join(
                    f"<h2>{html.escape(n)}</h2><img src='/stream/{html.escape(n)}.mjpg' style='max-width:100%'>"
                    for n in names
                )
                or "<p>no video yet; reload in a moment</p>"
            )
            self._reply(
                200,
                "text/html; charset=utf-8",
                f"<!doctype html><title>xrtk video</title><body style='background:#111;color:#eee'>"
                f"{body}</body>".encode(),
            )
        elif path.startswith("/snapshot/") and path.endswith(".jpg"):
            jpeg = sink.snapshot(path[len("/snapshot/") : -4])
            self._reply(
                200 if jpeg else 404, "image/jpeg" if jpeg else "text/plain", jpeg or b"no frame yet\n"
            )
        elif path.startswith("/stream/") and path.endswith(".mjpg"):
            self._stream(path[len("/stream/") : -5])
        else:
            self._reply(404, "text/plain", b"not found\n")

    def _reply(self, code: int, ctype: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self, name: str) -> None:
        sink = self.owner
        with sink._lock:
            if sink.clients >= sink.settings.max_clients:
                full = True
            else:
                full = False
                sink.clients += 1
        if full:
            self._reply(503, "text/plain", b"too many viewers\n")
            return
        slot = sink._slot(name)
        seen = -1
        try:
            self.send_response(200)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.connection.settimeout(10.0)
            while not sink._stop.is_set():
                with slot.cv:
                    if slot.seq == seen:
                        slot.cv.wait(1.0)
                    if slot.seq == seen or not slot.jpeg:
                        continue
                    jpeg, seen = slot.jpeg, slot.seq
                self.wfile.write(
                    f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
                    + jpeg
                    + b"\r\n"
                )
                self.wfile.flush()
        except (TimeoutError, OSError):
            pass
        finally:
            with sink._lock:
                sink.clients -= 1


@hookimpl
def xrtk_video_sinks() -> list[Plugin]:
    return [
        Plugin(
            "browser",
            BrowserSink,
            BrowserSinkSettings,
            "MJPEG over HTTP for a web browser (default http://127.0.0.1:8080/)",
        )
    ]
